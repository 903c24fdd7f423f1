"""`workbench eval report`: every suite run once, then a Markdown review of their JSON reports with the paper's
figures beside ours and PNG plots: what an engineer puts in a review.

- `run_suites(out_dir, sizes)` runs the suites (the `workbench eval ...` commands and `workbench bench`), each writing
  `<out_dir>/<suite>.json`, and records each one's sizes, exit status, error and wall time in `<out_dir>/runs.json`.
- `render(out_dir)` builds `<out_dir>/report.md` and its plots from whatever JSON files are there: the paper's
  tables (segmentation, poses, pressing, filters, profiling) laid out as in the paper with its values beside ours,
  and the headline metrics of the suites the paper has no table for (self-filter, occlusion, calibration). A suite
  that is missing, failed or unreadable gets a line saying so. Rendering runs nothing, so `--render-only` can fix the
  layout without repeating a long run.

Every section names the command (the one that reproduces its JSON, rebuilt from the JSON's config) and its size.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import shlex
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Literal

from workbench.eval.review_sections import SECTIONS, num, table
from workbench.files import write_bytes_atomic

REPORT = "report.md"
RUNS = "runs.json"


@dataclass(frozen=True)
class Suite:
    """One JSON file of the report: the command that writes it and the arguments the report always passes."""

    name: str  # the file's stem, <out_dir>/<name>.json
    command: str  # the CLI words after `workbench`
    kind: str  # the "suite" field its JSON holds
    fixed: dict = field(default_factory=dict)
    # The config keys that make its size (and that are command arguments of the same name), shown in its section.
    size_keys: tuple[str, ...] = ()
    distributed: bool = False  # its command takes --ray: its units can run on a cluster (workbench/eval/distributed.py)


_PRESSING_PHYSICS = (
    "force_n",
    "load",
    "friction",
    "rock_friction",
    "steel_friction",
    "rock_density_kg_m3",
    "contact_timeconst_s",
    "duration_s",
    "standoff_m",
    "free_speed_m_s",
    "lateral_stiffness_n_m",
    "cone",
    "impratio",
    "noslip_iterations",
    "position_sigma_m",
    "pitch_sigma_rad",
    "sphere_radius_m",
    "detect_window_s",
    "still_speed_m_s",
)

# In the order they run: the cheap ones first, so that a broken one shows early.
SUITES = (
    Suite(
        "self-filter",
        "eval self-filter",
        "self-filter",
        {},
        ("scenario", "frames", "seed", "paddings"),
        distributed=True,
    ),
    Suite("occlusion", "eval occlusion", "occlusion", {}, ("scenario", "frames", "seed", "warmup"), distributed=True),
    Suite("filters", "eval filters", "filters", {}, ("scenario", "frames", "seed"), distributed=True),
    Suite(
        "segmentation",
        "eval segmentation",
        "segmentation",
        {"branch": "all"},
        ("branch", "rocks", "configs", "frames", "seed_base"),
        distributed=True,
    ),
    Suite(
        "poses",
        "eval poses",
        "poses",
        {"generator": "surface"},
        ("generator", "rocks", "configs", "frames", "seed_base", "sources"),
        distributed=True,
    ),
    Suite(
        "poses-centroid",
        "eval poses",
        "poses",
        {"generator": "centroid"},
        ("generator", "rocks", "configs", "frames", "seed_base", "sources"),
        distributed=True,
    ),
    Suite(
        "pressing",
        "eval pressing",
        "pressing",
        {},
        ("methods", "rocks", "configs", "frames", "seed_base", *_PRESSING_PHYSICS),
        distributed=True,
    ),
    Suite(
        "calibration",
        "eval calibration",
        "calibration",
        {},
        ("seed", "icp_frames", "icp_trials", "keypoint_frames", "noise_px", "noise_draws"),
        distributed=True,
    ),
    Suite("bench", "bench", "bench", {}, ("scenario", "replay", "frames", "warmup", "seed")),
)
SUITE_NAMES = tuple(s.name for s in SUITES)
SuiteName = Literal[
    "self-filter", "occlusion", "filters", "segmentation", "poses", "poses-centroid", "pressing", "calibration", "bench"
]  # SUITE_NAMES, for the CLI's choices
_BY_NAME = {s.name: s for s in SUITES}

# The paper's protocol; a suite not named runs at its command's defaults.
FULL_SIZES: dict[str, dict] = {
    "segmentation": {"configs": 30, "frames": 200},
    "pressing": {"configs": 11, "sweep_load": ("constant", "percussive")},
}
# The figures a maintainer reads (docs/report/), in under an hour on 2 cores: fewer layouts and frames per count.
STANDARD_SIZES: dict[str, dict] = {
    "filters": {"frames": 100},
    "segmentation": {"configs": 10, "frames": 10},
    "poses": {"configs": 10, "frames": 5},
    "poses-centroid": {"configs": 10, "frames": 5},
    "pressing": {"configs": 6, "sweep_load": ("constant", "percussive"), "progress": False},
}
# Tiny sizes for a smoke test of the whole report (a few minutes on 2 cores): the figures mean nothing.
QUICK_SIZES: dict[str, dict] = {
    "self-filter": {"frames": 3},
    "occlusion": {"frames": 6, "warmup": 3},
    "filters": {"frames": 4},
    "segmentation": {"rocks": (1, 3), "configs": 1, "frames": 2},
    "poses": {"rocks": (1, 3), "configs": 1, "frames": 2},
    "poses-centroid": {"rocks": (1, 3), "configs": 1, "frames": 2},
    "pressing": {"rocks": 3, "configs": 1, "frames": 2, "progress": False},
    "calibration": {"icp_frames": 2, "icp_trials": 1, "keypoint_frames": 6, "noise_draws": 1},
    "bench": {"frames": 20},
}


def command_function(suite: Suite) -> Callable[..., int]:
    """The CLI function that runs `suite` (imported here: the CLI imports this module's command)."""
    from workbench import cli

    *group, name = suite.command.split()
    return cli.GROUPS[group[0]][name] if group else cli.COMMANDS[name]


def command_defaults(command: Callable[..., int]) -> dict[str, object]:
    """Each flag of a command and its default, by argument name: a nested dataclass's fields as "press.force_n",
    the source's (`SourceArgs`) by their own names, as the CLI spells them; the pipeline's parameters left out."""
    from pipeline.config import PipelineParams
    from workbench.sources import SourceArgs

    out: dict[str, object] = {}
    for name, parameter in inspect.signature(command).parameters.items():
        default = parameter.default
        if isinstance(default, PipelineParams):
            continue
        if dataclasses.is_dataclass(default) and not isinstance(default, type):
            prefix = "" if isinstance(default, SourceArgs) else f"{name}."
            out |= {prefix + f.name: getattr(default, f.name) for f in dataclasses.fields(default)}
        else:
            out[name] = default
    return out


def _flag_name(defaults: dict[str, object], key: str) -> str | None:
    """The flag of `key` among a command's `defaults`: itself, or a nested dataclass's field of that name."""
    if key in defaults:
        return key
    return next((flag for flag in defaults if flag.rsplit(".", 1)[-1] == key), None)


# ---------------------------------------------------------------------------------------------------------------
# Running


def _flag(name: str, value: object) -> str:
    flag = "--" + name.replace("_", "-")
    if isinstance(value, bool):
        return flag if value else f"--no-{name.replace('_', '-')}"
    if isinstance(value, list | tuple):
        return " ".join([flag, *(shlex.quote(str(v)) for v in value)])
    return f"{flag} {shlex.quote(str(value))}"


def _json_value(value: object) -> object:
    """An argument as runs.json holds it: tuples as lists, paths as strings."""
    if isinstance(value, tuple):
        return list(value)
    return str(value) if isinstance(value, Path) else value


def command_line(suite: Suite, arguments: dict, json_path: Path | None = None) -> str:
    """`./wb ...` with `arguments` as flags (and `--json json_path`)."""
    parts = ["./wb", suite.command] + [_flag(k, v) for k, v in arguments.items()]
    if json_path is not None:
        parts.append(_flag("json", json_path))
    return " ".join(parts)


def run_command(suite: Suite, arguments: dict, json_path: Path) -> int:
    """Run the suite's command with `arguments` through the CLI, as its `command_line` reads; its exit status."""
    from workbench import cli

    argv = shlex.split(command_line(suite, arguments, json_path))[1:]
    try:
        cli.main(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    return 0


def _read_runs(out_dir: Path) -> dict:
    try:
        runs = json.loads((out_dir / RUNS).read_text())
        return runs if isinstance(runs, dict) and isinstance(runs.get("suites"), dict) else {"suites": {}}
    except (OSError, ValueError):
        return {"suites": {}}


def _commit() -> str | None:
    """The checkout's commit (with "+changes" when the tree differs from it), None outside a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True)
    except OSError:
        return None
    if sha.returncode != 0:
        return None
    return sha.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def run_suites(
    out_dir: Path,
    sizes: dict[str, dict],
    suites: Sequence[str] = SUITE_NAMES,
    preset: str = "custom",
    log: Callable[[str], None] = print,
    common: dict | None = None,
    ray: str | None = None,
) -> dict[str, dict]:
    """Run each of `suites` (in SUITES order) with its `sizes[name]` arguments and the `common` ones (e.g. the
    rig), writing `<out_dir>/<name>.json`; the distributed suites' units on the Ray cluster at `ray` (the others
    in-process).

    A suite that raises or returns non-zero is recorded as failed and the next one runs; its JSON from an earlier
    run is removed first, so the report never shows stale figures for it. `<out_dir>/runs.json` gets, per suite
    run, its command line, sizes, exit status, error and wall time (merged with the entries of suites not run now).
    Returns those entries."""
    unknown = [s for s in suites if s not in _BY_NAME]
    if unknown:
        raise ValueError(f"unknown suites {unknown}; known: {', '.join(SUITE_NAMES)}")
    from workbench.bench import host_description

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = _read_runs(out_dir)
    host = {**host_description(), "commit": _commit()}
    done: dict[str, dict] = {}
    for suite in (s for s in SUITES if s.name in suites):
        path = out_dir / f"{suite.name}.json"
        path.unlink(missing_ok=True)
        arguments = {**suite.fixed, **sizes.get(suite.name, {}), **(common or {})}
        if ray is not None and suite.distributed:
            arguments["ray"] = ray
        entry = {
            "command": command_line(suite, arguments, path),
            "sizes": {k: _json_value(v) for k, v in arguments.items()},
            "preset": preset,
            "host": host,
            "rc": None,
            "error": None,
        }
        log(f"== {suite.name}: {entry['command']}")
        t0 = time.perf_counter()
        try:
            entry["rc"] = run_command(suite, arguments, path)
        except Exception as e:  # one broken suite must not cost the others' figures
            entry["error"] = f"{type(e).__name__}: {e}"
            entry["traceback"] = traceback.format_exc(limit=8)
            log(entry["traceback"])
        entry["wall_s"] = time.perf_counter() - t0
        entry["finished"] = datetime.now().isoformat(timespec="seconds")
        if entry["rc"] == 0 and not path.exists():
            entry["error"] = f"the command returned 0 but wrote no {path.name}"
        status = "ok" if entry["rc"] == 0 and entry["error"] is None else f"FAILED ({entry['error'] or entry['rc']})"
        log(f"== {suite.name}: {status} in {entry['wall_s']:.1f} s")
        done[suite.name] = entry
        runs["suites"][suite.name] = entry
        write_bytes_atomic(out_dir / RUNS, json.dumps(runs, indent=2).encode())
    return done


# ---------------------------------------------------------------------------------------------------------------
# The command and size of each JSON, for its section


ROCK_KEYS = ("rock_family", "rock_meshes")  # the simulated rocks, in every suite's config that has them


def _config_value(config: dict, key: str) -> object:
    """`config[key]`, else the first nested dict's (pressing's physics settings sit in sub-dicts)."""
    if key in config:
        return config[key]
    for value in config.values():
        if isinstance(value, dict) and key in value:
            return value[key]
    return None


def _size_values(suite: Suite, report: dict) -> dict:
    config = report.get("config", {})
    values = {k: _config_value(config, k) for k in (*suite.size_keys, *ROCK_KEYS)}
    if "sources" in suite.size_keys:  # eval poses keeps its sources as the metrics' keys
        values["sources"] = list(report["metrics"])
    return {k: v for k, v in values.items() if v is not None}


def reproducing_command(suite: Suite, report: dict, json_path: Path) -> str:
    """The command that writes this JSON again: its size arguments where they differ from the command's defaults."""
    defaults = command_defaults(command_function(suite))
    arguments = {}
    for key, value in _size_values(suite, report).items():
        flag = _flag_name(defaults, key)
        if flag is None or flag == "json":
            continue
        default = defaults[flag]
        if value != (list(default) if isinstance(default, tuple) else default):
            arguments[flag] = value
    return command_line(suite, arguments, json_path)


def _size_line(suite: Suite, report: dict) -> str:
    parts = []
    for key, value in _size_values(suite, report).items():
        if key in _PRESSING_PHYSICS:
            continue
        shown = ", ".join(str(v) for v in value) if isinstance(value, list) else value
        parts.append(f"{key} {shown}")
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------------------------------
# Rendering


def load_report(path: Path, kind: str) -> tuple[dict | None, str | None]:
    """(report, None), or (None, why it cannot be used); (None, None) when the file does not exist."""
    if not path.exists():
        return None, None
    try:
        report = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return None, f"`{path.name}` could not be read: {type(e).__name__}: {e}"
    if not isinstance(report, dict) or not isinstance(report.get("metrics"), dict):
        return None, f'`{path.name}` is not a suite report (no "metrics" object)'
    if report.get("suite") != kind:
        return None, f"`{path.name}` holds suite {report.get('suite')!r}, expected {kind!r}"
    return report, None


def _wall_s(run: dict | None, report: dict | None) -> float | None:
    """A suite's wall time: that of its last run under `eval report` (runs.json), else what its own command recorded
    in its JSON (a suite run by hand)."""
    if run is not None and run.get("wall_s") is not None:
        return run["wall_s"]
    wall = report.get("wall_s") if report is not None else None
    return wall if isinstance(wall, (int, float)) else None


def _status(name: str, report: dict | None, problem: str | None, run: dict | None) -> str:
    """What the suites table says of a suite: "ok", or what is wrong with its JSON or its last run."""
    if run is not None and (run.get("error") or run.get("rc") != 0):
        why = run.get("error") or f"exit status {run.get('rc')}"
        return f"failed: {why}" if report is None else f"failed after writing its JSON (shown below): {why}"
    if problem:
        return f"unusable: {problem}"
    if report is None:
        return f"missing: no `{name}.json` (not run)"
    return "ok"


def render(out_dir: Path) -> Path:
    """Write `<out_dir>/report.md` (and its PNG plots) from the suites' JSON files there; return its path."""
    out_dir = Path(out_dir)
    runs_file = out_dir / RUNS
    runs = _read_runs(out_dir)
    loaded: dict[str, tuple[dict | None, str | None]] = {
        s.name: load_report(out_dir / f"{s.name}.json", s.kind) for s in SUITES
    }
    status = {s.name: _status(s.name, *loaded[s.name], runs["suites"].get(s.name)) for s in SUITES}
    presets = {r.get("preset") for r in runs["suites"].values()} - {None}
    preset = presets.pop() if len(presets) == 1 else "standard"
    rig_files = {r.get("sizes", {}).get("rig") for r in runs["suites"].values()}
    rig_flag = f" --rig {rig_files.pop()}" if len(rig_files) == 1 and None not in rig_files else ""
    lines = [
        "# Perception workbench: evaluation report",
        "",
        f"Generated {datetime.now().isoformat(timespec='seconds')} from the JSON files in `{out_dir}`. Each section "
        "names the command that reproduces its JSON and its size; regenerate everything with `./wb eval report "
        f"--out {out_dir} --preset {preset}{rig_flag}` (`quick`: the smoke-test sizes, `full`: the paper's "
        "protocol), or only this page with `--render-only`.",
        "",
    ]
    rigs = sorted({str(r["config"]["rig"]) for r, _ in loaded.values() if r and r.get("config", {}).get("rig")})
    if rigs:
        lines += [f"Site (rig): {', '.join(rigs)} (each suite's command names its rig file with `--rig`).", ""]
    hosts = {json.dumps(r["host"], sort_keys=True): r["host"] for r in runs["suites"].values() if r.get("host")}
    for host in hosts.values():
        lines += [
            f"Measured on {host.get('platform')}, {host.get('cpus')} CPUs (1-min load average "
            f"{num(host.get('load_avg_1min'), 2)} at the start), commit {host.get('commit') or 'unknown'}.",
            "",
        ]
    if runs_file.exists() and not runs["suites"]:
        lines += [f"> `{RUNS}` could not be read: no failures shown, and only the wall times the JSON files hold.", ""]
    walls = {name: _wall_s(runs["suites"].get(name), report) for name, (report, _) in loaded.items()}
    total = sum(w for w in walls.values() if w is not None)
    rows = []
    for s in SUITES:
        run = runs["suites"].get(s.name, {})
        wall = walls[s.name]
        rows.append([f"`{s.name}`", status[s.name], run.get("preset", "–"), num(wall, 1) if wall is not None else "–"])
    lines += ["## Suites", "", *table(["suite", "status", "preset", "wall time [s]"], rows, left=3)]
    if total:
        lines += [f"Total wall time of the suites above: {total:.0f} s ({total / 60:.1f} min).", ""]
    for title, names, section in SECTIONS:
        lines += [f"## {title}", ""]
        reports = {}
        for name in names:
            report, _ = loaded[name]
            if status[name] != "ok":
                lines += [f"> `{name}`: {status[name]}.", ""]
            if report is None:
                continue
            reports[name] = report
            suite = _BY_NAME[name]
            wall = walls[name]
            ran = runs["suites"].get(name, {})
            # The command that ran (with its rig file, which the JSON names only), else one rebuilt from the JSON.
            command = (
                ran["command"]
                if ran.get("rc") == 0 and ran.get("command")
                else reproducing_command(suite, report, out_dir / f"{name}.json")
            )
            size = _size_line(suite, report) + (f"; wall time {wall:.1f} s" if wall is not None else "")
            lines += [f"- `{name}.json`: `{command}`", f"  (size: {size})"]
        if not reports:
            continue
        lines.append("")
        try:
            lines += section(reports, out_dir)
        except Exception as e:  # a report of an older or hand-edited schema: say what is wrong, render the rest
            files = ", ".join(f"`{n}.json`" for n in reports)
            lines += [f"> {title}: could not be rendered from {files}: {type(e).__name__}: {e}"]
        lines.append("")
    path = out_dir / REPORT
    text = re.sub(r"\n{3,}", "\n\n", "\n".join(lines)).rstrip() + "\n"  # one blank line between blocks
    write_bytes_atomic(path, text.encode())
    return path
