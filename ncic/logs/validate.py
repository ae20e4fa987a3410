"""A small JSON Schema validator for the subset ncic's schemas use.

Keywords: type (one or a list), properties, required, items, minItems, maxItems, minimum,
maximum, enum, const. Anything else is ignored (as a validator must for unknown keywords).
Schemas are compiled once into closures: validating a 1 kHz × 60 s log stays a matter of seconds
(jsonschema's generic validator is ~10× slower and is not a dependency of ncic).
"""

from __future__ import annotations

from collections.abc import Callable

Check = Callable[[object, str, list], None]


def _is_type(v: object, t: str) -> bool:
    if t == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if t == "integer":
        if isinstance(v, bool):
            return False
        return isinstance(v, int) or (isinstance(v, float) and v.is_integer())
    if t == "string":
        return isinstance(v, str)
    if t == "boolean":
        return isinstance(v, bool)
    if t == "array":
        return isinstance(v, list)
    if t == "object":
        return isinstance(v, dict)
    if t == "null":
        return v is None
    return True


def compile_schema(schema: dict) -> Check:
    """Return check(value, path, errors) that appends 'path: message' strings to errors."""
    if not isinstance(schema, dict):
        return lambda v, p, e: None
    checks: list[Check] = []
    typ = schema.get("type")
    if typ is not None:
        types = [typ] if isinstance(typ, str) else list(typ)

        def c_type(v, p, e, types=types):
            if not any(_is_type(v, t) for t in types):
                e.append(f"{p or '$'}: expected {'|'.join(types)}, got {type(v).__name__}")
        checks.append(c_type)
    if "enum" in schema:
        allowed = list(schema["enum"])
        checks.append(
            lambda v, p, e: None if v in allowed else e.append(f"{p or '$'}: {v!r} not in {allowed}")
        )
    if "const" in schema:
        const = schema["const"]
        checks.append(lambda v, p, e: None if v == const else e.append(f"{p or '$'}: must be {const!r}"))
    lo, hi = schema.get("minimum"), schema.get("maximum")
    if lo is not None or hi is not None:
        def c_range(v, p, e):
            if _is_type(v, "number"):
                if lo is not None and v < lo:
                    e.append(f"{p or '$'}: {v} < minimum {lo}")
                if hi is not None and v > hi:
                    e.append(f"{p or '$'}: {v} > maximum {hi}")
        checks.append(c_range)
    props = {k: compile_schema(s) for k, s in (schema.get("properties") or {}).items()}
    required = list(schema.get("required") or [])
    if props or required:
        def c_obj(v, p, e):
            if not isinstance(v, dict):
                return
            for k in required:
                if k not in v:
                    e.append(f"{p or '$'}: missing required '{k}'")
            for k, chk in props.items():
                if k in v:
                    chk(v[k], f"{p}.{k}" if p else k, e)
        checks.append(c_obj)
    min_items, max_items = schema.get("minItems"), schema.get("maxItems")
    items = schema.get("items")
    item_chk = compile_schema(items) if isinstance(items, dict) else None
    if min_items is not None or max_items is not None or item_chk is not None:
        def c_arr(v, p, e):
            if not isinstance(v, list):
                return
            if min_items is not None and len(v) < min_items:
                e.append(f"{p or '$'}: {len(v)} items < minItems {min_items}")
            if max_items is not None and len(v) > max_items:
                e.append(f"{p or '$'}: {len(v)} items > maxItems {max_items}")
            if item_chk is not None:
                for i, x in enumerate(v):
                    item_chk(x, f"{p}[{i}]", e)
        checks.append(c_arr)

    def check(v, p, e):
        for c in checks:
            c(v, p, e)
    return check


def validate(instance: object, schema: dict) -> list[str]:
    """All violations of schema by instance ('' list when valid)."""
    errors: list[str] = []
    compile_schema(schema)(instance, "", errors)
    return errors


def schema_problems(schema: object) -> list[str]:
    """Structural problems of a schema itself (the subset we rely on)."""
    out: list[str] = []

    def walk(s, p):
        if not isinstance(s, dict):
            out.append(f"{p or '$'}: schema must be an object")
            return
        t = s.get("type")
        known = {"number", "integer", "string", "boolean", "array", "object", "null"}
        for x in [t] if isinstance(t, str) else (t or []):
            if x not in known:
                out.append(f"{p or '$'}: unknown type {x!r}")
        for k, sub in (s.get("properties") or {}).items():
            walk(sub, f"{p}.properties.{k}")
        if isinstance(s.get("items"), dict):
            walk(s["items"], f"{p}.items")
        if not isinstance(s.get("required", []), list):
            out.append(f"{p or '$'}: required must be a list")
    walk(schema, "")
    return out
