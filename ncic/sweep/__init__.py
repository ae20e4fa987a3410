"""Design sweeps on Dask distributed: ``ncic sweep``.

A sweep is a list of :class:`~ncic.sweep.points.Point` s — ``--set`` overrides of one config,
each validated before anything runs and keyed by a hash of its resolved config — run as Dask
tasks (:mod:`ncic.sweep.engine`: an embedded ``LocalCluster`` or an existing scheduler), each task
one ``Session(...).run()`` reduced to a row of metrics (:mod:`ncic.sweep.task`), the rows
stored per run so that a sweep resumes (:mod:`ncic.sweep.results`) and drawn against a
parameter (:mod:`ncic.sweep.plot`).
"""

from ncic.sweep.points import Point, build_points, parse_grid, parse_range

__all__ = ["Point", "build_points", "parse_grid", "parse_range"]
