"""`workbench tune`: a search over the pipeline's tunable parameters (their ranges declared once, with the fields,
in pipeline/config.py) for an objective on simulated tuning seeds, then the best parameters against the defaults on
held-out seeds that the search never saw.

The search is Ray Tune's: each trial (a parameter set) is a Ray task, Optuna's TPE sampler proposes the next set
from the trials so far (the defaults are the first), and ASHA stops a poor trial early. A trial scores its
parameters on the tuning seeds in `batches`, reporting its objective after each, so a trial below the median of
those that reached the same batch stops there. The segmentation layouts are rendered once, before the search, and
kept in Ray's object store for every trial (docs/experiments/scale.md: a tenth of a trial's former cost).

Objective, maximised: `segmentation_weight` x the point-cloud branch's consistent % (frames whose rock count is
exact; tuning seed k is a layout of rocks[k mod len(rocks)] rocks) + `pressing_weight` x the pressing trials'
success % (ours:pcl+img on rocks-6 scenes of the same seeds, `workbench eval pressing`'s protocol). With
`max_rocks_ms`, the latency is a constraint: a trial whose median time up to the rocks exceeds it scores
LATENCY_PENALTY less.

Written to --out: best_params.yaml (a file `--params` accepts), trials.csv and tune.json (every trial: parameters,
objective, batches run), objective.png (objective against trial, best so far), importance.png (each parameter's
importance to the objective, Optuna's PED-ANOVA over the trials that ran every batch) and report.md.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import TUNABLES, ConfigError, PipelineParams, from_dict, get_path, to_dict, with_value
from workbench.files import write_bytes_atomic, write_yaml_atomic

LATENCY_PENALTY = 100.0  # points off a trial's objective that breaks the latency constraint


@dataclass(frozen=True)
class TuneArgs:
    """What `workbench tune` searches, on which seeds, for which objective."""

    parameters: tuple[str, ...] = (
        "rock_segmentation.eps_m",
        "rock_segmentation.min_points",
        "rock_segmentation.split_crease_m",
    )
    """Dotted paths of the tunable parameters to search (their ranges are the parameter definitions')."""
    segmentation_weight: float = 1.0
    """Weight of the point-cloud branch's consistent % in the objective."""
    pressing_weight: float = 0.0
    """Weight of the pressing trials' success % in the objective (each tuning seed then also a pressing scene)."""
    rocks: tuple[int, ...] = (5, 7)
    """Rock counts of the segmentation layouts; tuning seed k has rocks[k mod len(rocks)] rocks."""
    tuning_seeds: int = 60
    """How many tuning seeds (layouts) a trial that runs to the end scores."""
    tuning_seed_base: int = 3000
    """First tuning seed; keep it apart from the held-out seeds (and the segmenter's training seeds, below 1000)."""
    frames: int = 2
    """Frames per layout (same layout, different sensor noise)."""
    batches: int = 3
    """The tuning seeds are scored in this many batches; after each, ASHA may stop a poor trial."""
    trials: int = 40
    """Parameter sets to try (the defaults among them, first)."""
    workers: int = 2
    """Trials run at once (each on one CPU)."""
    max_rocks_ms: float | None = None
    """Latency constraint: a median time of the pipeline up to the rocks above this [ms] costs LATENCY_PENALTY
    (measured on each layout's frames after its first)."""
    held_out_seed_base: int = 2000
    """First held-out seed of the final evaluation (the search never sees them)."""
    held_out_configs: int = 30
    """Held-out layouts per rock count of the final evaluation."""
    sampler_seed: int = 0
    """Seed of Optuna's sampler."""

    def rocks_of(self, seed: int) -> int:
        """The rock count of tuning seed `seed`'s layout."""
        return self.rocks[(seed - self.tuning_seed_base) % len(self.rocks)]

    def __post_init__(self) -> None:
        known = {t.path for t in TUNABLES}
        if unknown := [p for p in self.parameters if p not in known]:
            raise ConfigError(f"tune --parameters: not tunable: {unknown}; tunable: {', '.join(sorted(known))}")
        if not self.parameters:
            raise ConfigError("tune --parameters: name at least one")
        if (
            self.segmentation_weight < 0
            or self.pressing_weight < 0
            or not (self.segmentation_weight or self.pressing_weight)
        ):
            raise ConfigError("tune: the weights must be >= 0, one of them > 0")
        for name in ("tuning_seeds", "frames", "batches", "trials", "workers", "held_out_configs"):
            if getattr(self, name) < 1:
                raise ConfigError(f"tune --{name.replace('_', '-')}: expected >= 1, got {getattr(self, name)}")
        if self.max_rocks_ms is not None and self.frames < 2:
            raise ConfigError("tune --max-rocks-ms: needs --frames >= 2 (a layout's first frame is a warm-up)")
        if self.batches > self.tuning_seeds:
            raise ConfigError(f"tune --batches ({self.batches}) must not exceed --tuning-seeds ({self.tuning_seeds})")
        seeds = range(self.tuning_seed_base, self.tuning_seed_base + self.tuning_seeds)
        held_out = range(self.held_out_seed_base, self.held_out_seed_base + self.held_out_configs)
        if set(seeds) & set(held_out):
            raise ConfigError("tune: the tuning seeds overlap the held-out seeds; move --tuning-seed-base")


def search_space(paths: tuple[str, ...]) -> dict:
    """Ray Tune's space of the parameters at `paths`, from their declared ranges and steps."""
    from ray import tune

    space = {}
    for t in (t for t in TUNABLES if t.path in paths):
        space[t.path] = (
            tune.qrandint(int(t.min), int(t.max), int(t.step)) if t.integer else tune.quniform(t.min, t.max, t.step)
        )
    return space


def with_values(params: PipelineParams, values: dict) -> PipelineParams:
    """`params` with each dotted path of `values` set, checked as a parameters file is."""
    for path, value in values.items():
        params = with_value(params, path, value)
    return params


@dataclass(frozen=True)
class Score:
    """What a trial has seen so far: the objective and its parts."""

    objective: float
    consistent_pct: float | None
    success_pct: float | None
    rocks_ms_p50: float | None


def score(counted: list[tuple[int, object]], pressed: list[dict], args: TuneArgs) -> Score:
    """The objective of the frames scored (`counted`: (rock count, FrameMatch), each layout's frames in order) and
    the pressing trials run. The latency leaves out each layout's first frame: a fresh pipeline's first step costs
    several times a later one (140-410 ms against ~60, docs/experiments/scale.md)."""
    consistent = 100.0 * float(np.mean([m.n_predicted == n for n, m in counted])) if counted else None
    success = 100.0 * float(np.mean([t["outcome"] == "success" for t in pressed])) if pressed else None
    later = [m.rocks_s for k, (_, m) in enumerate(counted) if k % args.frames]
    latency = 1e3 * float(np.median(later)) if later else None
    objective = args.segmentation_weight * (consistent or 0.0) + args.pressing_weight * (success or 0.0)
    if args.max_rocks_ms is not None and latency is not None and latency > args.max_rocks_ms:
        objective -= LATENCY_PENALTY
    return Score(objective, consistent, success, latency)


def trial(config: dict, *, args: TuneArgs, base: dict, rig_path: str | None, layouts: dict[int, Any]) -> None:
    """One trial (Ray Tune's function trainable): `config`'s parameters on the tuning seeds, batch by batch. The
    segmentation layouts come rendered (`layouts`: tuning seed -> Ray object of its `Layout`), and each is scored by a
    copy of `unused_pipeline`: both as fresh as `eval segmentation`'s, without its set-up of a config."""
    import ray
    from ray import tune

    from workbench.eval.commands import sim_pipeline
    from workbench.eval.pressing import OutcomeParams, ReachingParams, SceneArgs, pressing_config
    from workbench.eval.segmentation import score_layout
    from workbench.pipelines import resolve_rig
    from workbench.sim.pressing import PressingParams

    params = with_values(from_dict(PipelineParams, base), config)
    rig = resolve_rig(None if rig_path is None else Path(rig_path))
    make = partial(sim_pipeline, rig)
    template = unused_pipeline(rig)
    seeds = np.arange(args.tuning_seed_base, args.tuning_seed_base + args.tuning_seeds)
    counted: list[tuple[int, object]] = []
    pressed: list[dict] = []
    method = "ours:pcl+img"
    for batch, batch_seeds in enumerate(np.array_split(seeds, args.batches)):
        for seed in (int(s) for s in batch_seeds):
            n = args.rocks_of(seed)
            if args.segmentation_weight > 0:
                matches = score_layout(ray.get(layouts[seed]), copy.deepcopy(template), params)
                counted += [(n, m) for m in matches]
            if args.pressing_weight > 0:  # ours:pcl+img: the parameters' own generator over both sources
                unit = pressing_config(
                    0, seed, SceneArgs(6, 20, rig, "rounded", None), make, {method: params}, params,
                    [PressingParams()], ReachingParams(), OutcomeParams(), 0,
                )  # fmt: skip
                pressed += unit["trials"][0][method]
        s = score(counted, pressed, args)
        tune.report(
            {"objective": s.objective, "batch": batch + 1, **{k: v for k, v in s.__dict__.items() if k != "objective"}}
        )


def unused_pipeline(rig: Any) -> Any:
    """The rig's pipeline, built once in each worker process (Tune reuses a trial's process for the next;
    `per_process`) and never stepped: each layout is scored by a copy of it."""
    from workbench.eval.commands import sim_pipeline
    from workbench.eval.distributed import per_process, rig_key

    return per_process(("unused pipeline", rig_key(rig)), lambda: sim_pipeline(rig))


def tuning_layout(n_rocks: int, seed: int, frames: int, rig_path: str | None) -> Any:
    """A tuning seed's segmentation layout, rendered once for every trial (a Ray task)."""
    from workbench.eval.segmentation import render_layout
    from workbench.pipelines import resolve_rig

    return render_layout(n_rocks, seed, frames, resolve_rig(None if rig_path is None else Path(rig_path)))


def render_tuning_layouts(args: TuneArgs, rig_path: Path | None, progress: bool) -> dict[int, Any]:
    """Tuning seed -> Ray object of its rendered `Layout`, every one rendered (as Ray tasks, one CPU each) before the
    search starts: a trial waiting on a render would hold the CPU the render needs. {} where no segmentation is
    weighted."""
    import ray
    from tqdm import tqdm

    if args.segmentation_weight <= 0:
        return {}
    remote = ray.remote(num_cpus=1)(tuning_layout)
    path = None if rig_path is None else str(rig_path)
    seeds = range(args.tuning_seed_base, args.tuning_seed_base + args.tuning_seeds)
    layouts = {s: remote.remote(args.rocks_of(s), s, args.frames, path) for s in seeds}
    pending = {ref: seed for seed, ref in layouts.items()}
    with tqdm(total=len(pending), desc="tuning layouts", unit="layout", disable=not progress) as bar:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            seed = pending.pop(done[0])
            try:
                ray.get(done[0])  # in shared memory: a view, not a copy
            except ray.exceptions.RayError as error:
                raise RuntimeError(f"tune: tuning seed {seed} could not be rendered: {error}") from error
            bar.update(1)
    return layouts


def search_run_config(out: Path, progress: bool) -> Any:
    """Ray Tune's run settings: a search of its own in --out (one used before keeps its earlier searches), and a trial
    whose worker dies run again from its start, as an eval unit is (`RETRIES`)."""
    from ray import tune

    from workbench.eval.distributed import RETRIES

    return tune.RunConfig(
        name=f"search-{time.strftime('%Y%m%d-%H%M%S')}",
        storage_path=str((out / "ray").resolve()),
        verbose=1 if progress else 0,
        failure_config=tune.FailureConfig(max_failures=RETRIES),
    )


def run_search(args: TuneArgs, base: PipelineParams, rig_path: Path | None, out: Path, progress: bool) -> list[dict]:
    """The search's trials, in the order they were made: parameters, last report, batches run."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    defaults = {p: get_path(base, p) for p in args.parameters}
    search = OptunaSearch(metric="objective", mode="max", points_to_evaluate=[defaults], seed=args.sampler_seed)
    layouts = render_tuning_layouts(args, rig_path, progress)
    trainable = tune.with_parameters(
        trial, args=args, base=to_dict(base), rig_path=None if rig_path is None else str(rig_path), layouts=layouts
    )
    tuner = tune.Tuner(
        tune.with_resources(trainable, {"cpu": 1}),
        param_space=search_space(args.parameters),
        tune_config=tune.TuneConfig(
            metric="objective",
            mode="max",
            search_alg=ConcurrencyLimiter(search, max_concurrent=args.workers),
            scheduler=ASHAScheduler(time_attr="batch", max_t=args.batches, grace_period=1, reduction_factor=2),
            num_samples=args.trials,
            reuse_actors=True,  # a trial's process, its imports and compiled kernels serve the next
        ),
        run_config=search_run_config(out, progress),
    )
    grid = tuner.fit()
    rows = []
    for result in grid:
        metrics = result.metrics or {}
        rows.append(
            {
                "trial": metrics.get("trial_id", ""),
                # Ray names a trial's folder trial_<id>_<n>_...: n counts the trials in the order it made them.
                "made": int(Path(result.path).name.split("_")[2]) if result.path else 0,
                "parameters": {p: result.config.get(p) for p in args.parameters},
                "objective": metrics.get("objective"),
                "consistent_pct": metrics.get("consistent_pct"),
                "success_pct": metrics.get("success_pct"),
                "rocks_ms_p50": metrics.get("rocks_ms_p50"),
                "batches": metrics.get("batch", 0),
                "error": None if result.error is None else str(result.error).splitlines()[0],
                "wall_s": metrics.get("time_total_s"),
            }
        )
    return sorted(rows, key=lambda r: r["made"])


def ran_every_batch(row: dict, batches: int) -> bool:
    """Whether ASHA let the trial run to the end: then its objective is on every tuning seed, comparable."""
    return row["batches"] == batches and row["objective"] is not None


def importance(rows: list[dict], args: TuneArgs) -> dict[str, float]:
    """Each parameter's importance to the objective (Optuna's PED-ANOVA, summing to 1) over the trials that ran every
    batch; {} with fewer than 3 of them."""
    import optuna

    complete = [r for r in rows if ran_every_batch(r, args.batches)]
    if len(complete) < 3:
        return {}
    ranges = {t.path: t for t in TUNABLES if t.path in args.parameters}
    distributions = {
        p: optuna.distributions.IntDistribution(int(t.min), int(t.max), step=int(t.step))
        if t.integer
        else optuna.distributions.FloatDistribution(t.min, t.max)
        for p, t in ranges.items()
    }
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize")
    for r in complete:
        values = {p: (int(v) if ranges[p].integer else float(v)) for p, v in r["parameters"].items()}
        study.add_trial(optuna.trial.create_trial(params=values, distributions=distributions, value=r["objective"]))
    # PED-ANOVA: how much a parameter's distribution in the best trials differs from the rest's; numpy only, and meant
    # for few trials (fANOVA's forests need scikit-learn and many more).
    evaluator = optuna.importance.PedAnovaImportanceEvaluator(target_quantile=0.25)
    return {p: float(v) for p, v in optuna.importance.get_param_importances(study, evaluator=evaluator).items()}


def held_out_config(
    n_rocks: int, seed: int, frames: int, rig: Any, params_sets: dict[str, PipelineParams]
) -> dict[str, list]:
    """A held-out config rendered once and scored with each parameter set (label -> its frames' matches), each by a
    fresh pipeline: a unit of `held_out`."""
    from workbench.eval.segmentation import render_layout, score_layout

    layout = render_layout(n_rocks, seed, frames, rig)
    template = unused_pipeline(rig)
    return {label: score_layout(layout, copy.deepcopy(template), params) for label, params in params_sets.items()}


def held_out(
    args: TuneArgs, params_sets: dict[str, PipelineParams], rig_path: Path | None, ray: str | None, progress: bool
) -> dict[str, dict]:
    """Per parameter set (label -> parameters), the objective's parts on the held-out seeds: per rock count the
    consistent % (segmentation, every set on the same rendered frames), the success % (pressing, where weighted)."""
    from workbench.eval import pressing
    from workbench.eval.commands import sim_pipeline
    from workbench.eval.distributed import Unit, run_units
    from workbench.eval.segmentation import summarise
    from workbench.pipelines import resolve_rig
    from workbench.sim.pressing import PressingParams

    rig = resolve_rig(rig_path)
    out: dict[str, dict] = {label: {} for label in params_sets}
    if args.segmentation_weight > 0:
        configs = range(args.held_out_configs)
        seed = {c: args.held_out_seed_base + c for c in configs}
        units = [
            Unit((n, c), seed[c], held_out_config, (n, seed[c], args.frames, rig, params_sets))
            for n in args.rocks
            for c in configs
        ]
        results, failed = run_units(units, ray, "held-out configs", progress)
        for label, parts in out.items():
            matches = {n: [m for c in configs for m in results.get((n, c), {}).get(label, [])] for n in args.rocks}
            counted = {n: ms for n, ms in matches.items() if ms}  # a count whose units all failed has no row
            parts["consistent_pct"] = {n: summarise(n, ms)["consistent_pct"] for n, ms in counted.items()}
            parts["consistent_pct_mean"] = float(np.mean(list(parts["consistent_pct"].values())))
            later = [
                m.rocks_s for ms in counted.values() for k, m in enumerate(ms) if args.frames == 1 or k % args.frames
            ]
            parts["rocks_ms_p50"] = 1e3 * float(np.median(later))
            parts["failed"] = [f.report() for f in failed]
    for label, params in params_sets.items():
        parts = out[label]
        if args.pressing_weight > 0:
            from workbench.eval.pressing import OutcomeParams, ReachingParams

            metrics, _ = pressing.evaluate(
                ("ours:pcl+img",), 6, args.held_out_configs, 20, args.held_out_seed_base, partial(sim_pipeline, rig),
                params, PressingParams(), ReachingParams(), OutcomeParams(), progress=False, rig=rig, ray=ray,
            )  # fmt: skip
            parts["success_pct"] = metrics["methods"]["ours:pcl+img"]["pct"]["success"]
        parts["objective"] = args.segmentation_weight * parts.get(
            "consistent_pct_mean", 0.0
        ) + args.pressing_weight * parts.get("success_pct", 0.0)
    return out


def plots(rows: list[dict], batches: int, weights: dict[str, float], out: Path) -> None:
    """objective.png (each trial's objective in start order, the best so far of the complete ones) and
    importance.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    objective = np.array([np.nan if r["objective"] is None else r["objective"] for r in rows])
    complete = np.array([ran_every_batch(r, batches) for r in rows], bool)
    index = np.arange(1, len(rows) + 1)
    ax.scatter(index[complete], objective[complete], label="ran every batch", color="tab:blue")
    ax.scatter(index[~complete], objective[~complete], label="stopped early", color="tab:grey", marker="x")
    best = np.fmax.accumulate(np.where(complete, objective, np.nan))
    ax.step(index, best, where="post", color="tab:red", label="best so far")
    ax.set(xlabel="trial (start order)", ylabel="objective", title="workbench tune")
    ax.legend(loc="lower right")
    fig.tight_layout()
    _save(fig, out / "objective.png")
    fig, ax = plt.subplots(figsize=(6, 0.6 + 0.5 * max(len(weights), 1)))
    names = list(weights)
    ax.barh(names, [weights[n] for n in names], color="tab:blue")
    ax.set(xlabel="importance (PED-ANOVA)", title="parameters' importance to the objective")
    fig.tight_layout()
    _save(fig, out / "importance.png")
    plt.close("all")


def _save(fig, path: Path) -> None:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    write_bytes_atomic(path, buffer.getvalue())


def trials_csv(rows: list[dict], parameters: tuple[str, ...]) -> bytes:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    columns = ("objective", "consistent_pct", "success_pct", "rocks_ms_p50", "batches", "wall_s", "error")
    writer.writerow(["trial", *parameters, *columns])
    for r in rows:
        writer.writerow([r["trial"], *(r["parameters"][p] for p in parameters), *(r[c] for c in columns)])
    return buffer.getvalue().encode()


def report_markdown(summary: dict) -> str:
    """report.md: the search's setting, the best parameters against the defaults on the held-out seeds, the trials."""
    args, best, default = summary["args"], summary["best"], summary["default"]
    lines = [
        "# workbench tune",
        "",
        f"- Command: `{summary['command']}`",
        f"- Search: {len(summary['trials'])} trials ({summary['complete']} ran every batch), "
        f"{args['tuning_seeds']} tuning seeds from {args['tuning_seed_base']}, {args['frames']} frames each, "
        f"in {args['batches']} batches; {summary['wall_s']:.0f} s.",
        f"- Held out: seeds {args['held_out_seed_base']}-{args['held_out_seed_base'] + args['held_out_configs'] - 1} "
        f"per rock count {args['rocks']}.",
        "",
        "| parameter | default | best |",
        "|:--|--:|--:|",
        *(f"| `{p}` | {default['parameters'][p]:.4g} | {best['parameters'][p]:.4g} |" for p in args["parameters"]),
        "",
        "| on the held-out seeds | default | best |",
        "|:--|--:|--:|",
        f"| objective | {default['held_out']['objective']:.2f} | {best['held_out']['objective']:.2f} |",
    ]
    for n in default["held_out"].get("consistent_pct", {}):
        d, b = default["held_out"]["consistent_pct"][n], best["held_out"]["consistent_pct"][n]
        lines.append(f"| pcl consistent % at {n} rocks | {d:.1f} | {b:.1f} |")
    if "success_pct" in default["held_out"]:
        lines.append(
            f"| pressing success % | {default['held_out']['success_pct']:.1f} | {best['held_out']['success_pct']:.1f} |"
        )
    if "rocks_ms_p50" in default["held_out"]:
        lines.append(
            f"| time up to the rocks, p50 ms | {default['held_out']['rocks_ms_p50']:.1f} | "
            f"{best['held_out']['rocks_ms_p50']:.1f} |"
        )
    lines += ["", f"Beat the defaults on the held-out seeds: **{summary['beat_defaults']}**.", ""]
    lines += ["![objective](objective.png)", "", "![importance](importance.png)", ""]
    lines += ["| trial | " + " | ".join(f"`{p}`" for p in args["parameters"]) + " | objective | batches |"]
    lines += ["|:--|" + "--:|" * (len(args["parameters"]) + 2)]
    for r in sorted(summary["trials"], key=lambda r: -(r["objective"] if r["objective"] is not None else -1e9)):
        objective = "-" if r["objective"] is None else f"{r['objective']:.2f}"
        values = " | ".join(f"{r['parameters'][p]:.4g}" for p in args["parameters"])
        lines.append(f"| {r['trial']} | {values} | {objective} | {r['batches']} |")
    return "\n".join(lines) + "\n"


def tune_command(
    args: TuneArgs, base: PipelineParams, rig_path: Path | None, out: Path, ray: str, progress: bool, command: str
) -> int:
    """The search, the final evaluation and the files; 0 when it ran (whether or not the best beat the defaults)."""
    from workbench.eval.distributed import ray_cluster

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    with ray_cluster(ray):
        rows = run_search(args, base, rig_path, out, progress)
        complete = [r for r in rows if ran_every_batch(r, args.batches)]
        if not complete:
            raise RuntimeError(f"tune: no trial ran every batch; see {out / 'ray'}")
        best_row = max(complete, key=lambda r: r["objective"])
        best = with_values(base, best_row["parameters"])
        defaults = {p: get_path(base, p) for p in args.parameters}
        summary = {
            "command": command,
            "args": to_dict(args),
            "trials": rows,
            "complete": len(complete),
            "importance": importance(rows, args),
            "best": {"parameters": best_row["parameters"], "search_objective": best_row["objective"]},
            "default": {"parameters": defaults},
        }
        scored = held_out(args, {"best": best, "default": base}, rig_path, ray, progress)
        summary["best"]["held_out"], summary["default"]["held_out"] = scored["best"], scored["default"]
    summary["beat_defaults"] = summary["best"]["held_out"]["objective"] > summary["default"]["held_out"]["objective"]
    summary["wall_s"] = time.perf_counter() - t0
    write_yaml_atomic(out / "best_params.yaml", best)
    write_bytes_atomic(out / "trials.csv", trials_csv(rows, args.parameters))
    write_bytes_atomic(out / "tune.json", json.dumps(summary, indent=2).encode())
    plots(rows, args.batches, summary["importance"], out)
    write_bytes_atomic(out / "report.md", report_markdown(summary).encode())
    b, d = summary["best"]["held_out"]["objective"], summary["default"]["held_out"]["objective"]
    print(f"best {best_row['parameters']}: held-out objective {b:.2f} against the defaults' {d:.2f}")
    print(f"written: {out / 'best_params.yaml'}, {out / 'report.md'}")
    return 0
