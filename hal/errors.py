"""Errors of bad input, shared by the HAL and the application: :class:`ConfigError` and the
one-line message of a pydantic validation error, naming the key path.

The HAL validates its own sections (a backend's ``backend:``, an object source's
``objects.source``) and refuses what the hardware cannot do with the same error the run
config's loader raises, so every ``except ConfigError`` (exit 2 with the key path) catches both.
"""

from __future__ import annotations

import re
from typing import Any

from pydantic import ValidationError


class ConfigError(ValueError):
    """Bad input: the message names the key path (or the file)."""


#: union branch tags that pydantic puts in an error location and that are not keys: an object's
#: kind right after its index, a motion's kind right after ``motion``, the objects form and the
#: backend's kind right after ``backend`` (:data:`hal.config.BackendSection`)
_OBJECT_TAGS = ("point", "plane")
_MOTION_TAGS = ("cosine", "linear", "waypoints")
BACKEND_TAGS = ("sim", "can", "serial", "replay", "registered")


def format_loc(loc: tuple[Any, ...]) -> str:
    """pydantic's error location as a key path, ``("objects", 0, "plane", "point")`` ⇒
    ``objects[0].point``: union branch tags are dropped (an object's tag only right after its
    index, a motion's only right after ``motion``: ``point`` is also a key of a plane)."""
    out = ""
    prev: Any = None
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("FrameAt", "LinkAt") or str(part).startswith(("literal[", "function-", "constrained-")) or \
                "[" in str(part) or part in ("float", "int", "str", "bool") or \
                (part in _OBJECT_TAGS and isinstance(prev, int)) or (part in _MOTION_TAGS and prev == "motion") or \
                (part in ("list", "mapping") and prev == "objects") or \
                (part in BACKEND_TAGS and prev == "backend"):
            pass  # union branch tags, not keys
        else:
            out += ("." if out else "") + str(part)
        prev = part
    return out or "<root>"


def _message(err: dict[str, Any]) -> str:
    t, msg = err["type"], err["msg"]
    if t == "extra_forbidden":
        return "unknown key"
    if t == "missing":
        return "required key missing"
    if t == "greater_than":
        return f"must be > {err['ctx']['gt']}"
    if t == "greater_than_equal":
        return f"must be >= {err['ctx']['ge']}"
    if t == "less_than_equal":
        return f"must be <= {err['ctx']['le']}"
    if t == "less_than":
        return f"must be < {err['ctx']['lt']}"
    if t == "finite_number":
        return "must be a finite number"
    if t == "string_pattern_mismatch":
        return "must be a plain name (letters, digits, '_', ' ', '.', '+', '-')"
    return msg.removeprefix("Value error, ")


#: a validator's message that starts with a key path (``buses[0].drives[1].rated_torque: ...``)
_KEY_MSG_RE = re.compile(r"^([A-Za-z_]\w*(?:\[\d+\])*(?:\.[A-Za-z_]\w*(?:\[\d+\])*)*): (.*)$", re.S)


def validation_to_config_error(e: ValidationError, prefix: str = "") -> ConfigError:
    """One-line :class:`ConfigError` naming the key path of the most specific pydantic error.

    A model validator's message ``"key: what"`` is folded into the path (``robot.gravity: ...``);
    an unknown tag of a tagged union names the tag key (``objects[0].kind: ...``).
    """
    errs = e.errors()

    # A union (a sphere's ``at``) reports every branch's errors: the branch with the fewest
    # errors is the one meant, and its most specific (longest path) error the useful one.
    def branch(err: dict[str, Any]) -> str | None:
        return next((str(p) for p in err["loc"] if p in ("FrameAt", "LinkAt") or str(p).startswith("literal[")),
                    None)

    count: dict[str | None, int] = {}
    for x in errs:
        count[branch(x)] = count.get(branch(x), 0) + 1
    best = max(errs, key=lambda x: (-count[branch(x)] if branch(x) else 0, len(format_loc(x["loc"]))))
    path = format_loc(best["loc"])
    if prefix:
        path = prefix if path == "<root>" else f"{prefix}.{path}"
    msg = _message(best)
    if best["type"] == "union_tag_invalid":
        tag = str(best.get("ctx", {}).get("discriminator", "kind")).strip("'")
        path = tag if path == "<root>" else f"{path}.{tag}"
    else:
        m = _KEY_MSG_RE.match(msg)
        if m:
            path = m.group(1) if path == "<root>" else f"{path}.{m.group(1)}"
            msg = m.group(2)
    return ConfigError(f"{path}: {' '.join(msg.split())}")
