"""The eval suites' units of work, run in-process or as Ray tasks on a cluster (`--ray [ADDRESS]`).

A suite splits its work into units (a rock count x layout, a pressing scene, an ICP guess, a keypoint noise draw, a
fault, a self-filter padding; a single-stream suite is one unit), each a call of a module-level function whose
arguments name the unit completely (seed, scene, parameters), so that a unit runs the same wherever it runs: the
simulator renders inside it and only its metrics come back. Units that share a scene's frames render them once per
process (`per_process`). The results are keyed by the unit's key
and merged in key order, so a run's figures do not depend on which worker finished first.

- In-process (no `--ray`, the default): the units run one after another here; no Ray process is started.
- `--ray ADDRESS` (e.g. `127.0.0.1:6379`, or `auto`): the units are Ray tasks on that cluster, one CPU each. Every
  node needs this project installed in the environment the cluster runs (as a fresh `./wb` makes it).
- `--ray local`: a Ray instance started for the run on this machine, stopped at its end.

A task whose worker dies is retried (`RETRIES`); a unit that raises is reported by its key and seed in the suite's
`failed` list, and the suite's figures are made from the units that ran. Progress: units done, and the time left
at the rate so far.
"""

from __future__ import annotations

import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

RETRIES = 3  # times Ray reruns a task whose worker process died (an application error is not retried)
LOCAL = "local"


@dataclass(frozen=True)
class Unit:
    """One unit of a suite's work: `fn(*args)`, identified by `key` (sortable), from the scene of `seed`."""

    key: tuple
    seed: int
    fn: Callable[..., Any]
    args: tuple


@dataclass(frozen=True)
class Failure:
    """A unit that raised: where (its key and seed) and why (the exception's last line and traceback)."""

    key: tuple
    seed: int
    error: str
    traceback: str

    def report(self) -> dict:
        return {"unit": list(self.key), "seed": self.seed, "error": self.error}


def with_fresh_pipeline(
    evaluate_config: Callable[..., Any],
    n_rocks: int,
    seed: int,
    frames: int,
    make_pipeline: Callable[[], Any],
    *args: Any,
) -> Any:
    """A config of a suite as a unit: `evaluate_config(n_rocks, seed, frames, make_pipeline(), *args)`, the pipeline
    built where the unit runs (a pipeline does not travel to a worker)."""
    return evaluate_config(n_rocks, seed, frames, make_pipeline(), *args)


def config_units(
    evaluate_config: Callable[..., Any],
    rock_counts: Sequence[int],
    configs: int,
    seed_base: int,
    frames: int,
    make_pipeline: Callable[[], Any],
    *args: Any,
) -> list[Unit]:
    """A suite's units, one per rock count N x config c (key (N, c), seed seed_base + c), each
    `evaluate_config(N, seed, frames, make_pipeline(), *args)` with a pipeline of its own (`with_fresh_pipeline`)."""
    return [
        Unit(
            (n, c),
            seed_base + c,
            with_fresh_pipeline,
            (evaluate_config, n, seed_base + c, frames, make_pipeline, *args),
        )
        for n in rock_counts
        for c in range(configs)
    ]


_MADE: dict[tuple, Any] = {}  # per_process's value, for the one key it holds


def per_process(key: tuple, make: Callable[[], Any]) -> Any:
    """`make()`, made once in this process for `key` and kept until another key's is made or the in-process run of
    units ends: what the units of a run share on a worker, such as the frames they all render of one scene.
    `rig_key` names a rig in a key."""
    if key not in _MADE:
        _MADE.clear()
        _MADE[key] = make()
    return _MADE[key]


def rig_key(rig: Any) -> tuple:
    """A rig in a `per_process` key: its file where it has one (the same on every worker), else the object itself,
    hashed by identity and kept alive by the key (a rig built in code: shared in-process; each Ray task gets a copy of
    its own)."""
    return ("file", str(rig.path)) if getattr(rig, "path", None) is not None else ("object", rig)


def _call(unit: Unit) -> tuple[bool, Any]:
    """(True, the unit's result), or (False, (error, traceback)) where it raised."""
    try:
        return True, unit.fn(*unit.args)
    except Exception as error:  # a unit's failure is reported with its seed, not raised through the run
        return False, (f"{type(error).__name__}: {error}", traceback.format_exc())


@contextmanager
def ray_cluster(address: str | None) -> Iterator[str | None]:
    """Connected to the Ray cluster at `address` (LOCAL: one started here, stopped on exit) for the block; nothing
    without an address."""
    if address is None:
        yield None
        return
    import ray

    if ray.is_initialized():  # a caller (workbench tune, eval report) already connected: share its connection
        yield address
        return
    if address == LOCAL:  # bound to this machine only, as the project's other servers are
        ray.init(include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    else:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        yield address
    finally:
        ray.shutdown()


def run_units(
    units: Sequence[Unit], ray_address: str | None = None, desc: str = "units", progress: bool = True
) -> tuple[dict[tuple, Any], list[Failure]]:
    """(results by unit key, failures in key order) of `units`, in-process or on the Ray cluster at `ray_address`."""
    from tqdm import tqdm

    keys = [u.key for u in units]
    if len(set(keys)) != len(keys):
        raise ValueError(f"run_units: unit keys must be unique, got {keys}")
    outcomes: dict[tuple, tuple[bool, Any]] = {}
    bar = tqdm(total=len(units), desc=desc, unit="unit", disable=not progress)
    if ray_address is None:
        try:
            for unit in units:
                outcomes[unit.key] = _call(unit)
                bar.update(1)
        finally:
            _MADE.clear()  # the run's shared frames: the next run (in `eval report`, the next suite) has its own
    else:
        with ray_cluster(ray_address):
            import ray

            remote = ray.remote(num_cpus=1, max_retries=RETRIES, retry_exceptions=False)(_call)
            pending = {remote.remote(unit): unit for unit in units}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    unit = pending.pop(ref)
                    try:
                        outcomes[unit.key] = ray.get(ref)
                    except ray.exceptions.RayError as error:  # the worker died more than RETRIES times
                        outcomes[unit.key] = (False, (f"{type(error).__name__}: {error}", ""))
                    bar.update(1)
    bar.close()
    results, failures = {}, []
    by_key = {u.key: u for u in units}
    for key in sorted(outcomes):
        ok, value = outcomes[key]
        if ok:
            results[key] = value
        else:
            failures.append(Failure(key, by_key[key].seed, *value))
    return results, failures


def failure_lines(failures: Sequence[Failure]) -> list[str]:
    """One line per failed unit for a suite's printout."""
    return [f"failed: unit {f.key} (seed {f.seed}): {f.error}" for f in failures]


def finish(failed: Sequence[Failure], wall_s: float) -> int:
    """A suite's last lines: the units that failed (by key and seed), the wall time; its exit status, 1 where any
    failed."""
    for line in failure_lines(failed):
        print(line, file=sys.stderr)
    print(f"wall time: {wall_s:.1f} s")
    return 1 if failed else 0
