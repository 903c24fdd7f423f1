"""`workbench`: the command line. Each subcommand is a function whose documented arguments become its flags; its
body is a call into the module that does the work. Parameters are declared once, in their dataclasses: a command
that takes the pipeline's takes them as `--pipeline.SECTION.FIELD` flags over the file `--params` names (or the
paper's values), and the shared source arguments (`SourceArgs`) keep their short names (`--scenario`, `--replay`)."""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import logging
import re
import sys
import types
import typing
from pathlib import Path
from typing import Annotated, Literal

import tyro

from pipeline.config import ConfigError, PipelineParams, load_params
from workbench.calibrate import calibrate_icp, calibrate_keypoint_dataset, calibrate_keypoints, gui
from workbench.eval.calibration import eval_calibration
from workbench.eval.commands import (
    eval_filters,
    eval_occlusion,
    eval_poses,
    eval_pressing,
    eval_report,
    eval_segmentation,
    eval_self_filter,
)
from workbench.eval.faults import eval_faults
from workbench.pipelines import resolve_rig
from workbench.rig_new import rig_new
from workbench.ros import DdsError
from workbench.ros.bagfile import BagError
from workbench.sources import SourceArgs, SourceError
from workbench.sources.recording import RecordingError
from workbench.train.command import train_segmenter
from workbench.train.quantise import quantise_segmenter
from workbench.tune import TuneArgs

REPO_ROOT = Path(__file__).resolve().parent.parent
JAX_CACHE_DIR = REPO_ROOT / ".cache" / "jax"
RECORDINGS = REPO_ROOT / "recordings"

# The source's fields as top-level flags (--scenario, --frames, --replay, --source, ...).
Source = Annotated[SourceArgs, tyro.conf.OmitArgPrefixes]


def run(
    source: Source = SourceArgs(),
    rrd: Path | None = None,
    rrd_part_frames: int = 0,
    record: bool = True,
    record_bulk_max_hz: float = 0.0,
    serve: bool = False,
    live_view_max_hz: float = 10.0,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    calibration: Path | None = None,
    cameras: Path | None = None,
    gui_port: int = 8080,
    out_bag: Path | None = None,
    image_branch: bool = False,
    overlap: bool = True,
    out: str | None = None,
) -> int:
    """Run the pipeline on the simulator (or a saved recording, a ROS bag, or live ROS 2 topics) and log every
    intermediate to Rerun.

    Args:
        source: where the frames come from.
        rrd: Rerun recording to write; default recordings/<scenario>-seed<seed>.rrd (a bag's or recording's name).
        rrd_part_frames: write the recording in parts of this many frames, NAME-000.rrd, NAME-001.rrd, ... (`rerun
            NAME-*.rrd` opens them as one); 0: one file. Over a long run it bounds the Rerun sink's memory, which
            grows with what one stream has written. Not with --serve.
        record: log to Rerun (the recording, or the served viewer); --no-record runs without the Rerun sink, e.g.
            publishing to ROS 2 only (--out ros2), or to measure what the sink costs the loop. Not with --serve.
        record_bulk_max_hz: record each camera's images, stage-2 maps and the clouds at most this many frames a
            second (by the frames' stamps), the poses, rocks, image branch, joints, timings and warnings every frame;
            0: everything every frame. The bulk is most of what a frame costs the Rerun sink's CPU and the disk. In
            a recording in parts, a part's images begin at its first frame with the bulk.
        serve: also serve the Rerun web viewer on 127.0.0.1 and keep serving after the run until Ctrl-C.
        live_view_max_hz: with --serve, send the served viewer at most this many frames a second (the recording
            keeps every frame), the paper's output rate by default; 0: every frame its sink can take. Each frame
            sent costs the cores the loop runs on as much as the recording's.
        params: pipeline parameters file (YAML or TOML) under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the site's rig file (machine, grate, cameras; docs in pipeline/rig.py); default: the simulated lab.
        calibration: robot calibration file (T_base_aux, joint offsets); default: the rig's.
        cameras: camera calibration file from `workbench calibrate icp`; default: the extrinsics the source gives
            (a bag's /tf_static).
        gui_port: with --serve, the calibration and tuning app's port on 127.0.0.1 (taken: an error; 0: any free).
        out_bag: also write the outputs to this bag (NAME.bag ROS 1, NAME.mcap or NAME.db3 one-file ROS 2, else a
            ROS 2 folder): per frame the ranked poses (geometry_msgs/PoseArray, best first) and the robot-free cloud
            (sensor_msgs/PointCloud2), in the base frame, with the input stamps.
        image_branch: also run the image branch (instance segmentation of each camera's RGB-D, on a worker thread)
            beside the point-cloud one; off by default: where cores are few it slows the poses output (`workbench
            bench --image-branch` measures by how much).
        overlap: run stage 4 of each frame on a thread beside stages 1-3 of the next (workbench/live/loop.py); with
            --no-overlap each frame's whole step runs before the next one's starts.
        out: ros2 or ros2:DOMAIN also publishes the outputs live (workbench/sinks/ros2.py): the ranked poses, their
            scores and criteria, the robot-free cloud and the status, with the input stamps, in the base frame.
    """
    from workbench.live.run import run_live

    rrd = rrd or RECORDINGS / f"{source.label}.rrd"
    if rrd_part_frames < 0 or (rrd_part_frames and serve):
        raise SystemExit(f"run: --rrd-part-frames {rrd_part_frames}: expected 0 or more frames, and not with --serve")
    if serve and not record:
        raise SystemExit("run: --serve serves the Rerun viewer: not with --no-record")
    for flag, max_hz in (("--live-view-max-hz", live_view_max_hz), ("--record-bulk-max-hz", record_bulk_max_hz)):
        if not max_hz >= 0:
            raise SystemExit(f"run: {flag} {max_hz}: expected 0 (no bound) or more")
    return run_live(
        source, pipeline, rrd, resolve_rig(rig), calibration, cameras, params, serve, gui_port, out_bag,
        image_branch, overlap, out, rrd_part_frames, record, live_view_max_hz, record_bulk_max_hz,
    )  # fmt: skip


def play(
    bag: tyro.conf.Positional[Path],
    loop: bool = False,
    rate: float = 1.0,
    domain: int | None = None,
    localhost: bool = False,
    wait_s: float = 2.0,
) -> int:
    """Publish a recorded ROS 2 bag on its live topics at its own pace, without ROS (workbench/play.py), for a live
    run to read (`workbench run --source ros2`): a rehearsal of the machine's streams.

    Args:
        bag: ROS 2 bag folder, .mcap or .db3 file.
        loop: play it again and again (its header stamps moved on each time) until Ctrl-C.
        rate: pace relative to the recording's (2 plays twice as fast).
        domain: DDS domain; default: ROS_DOMAIN_ID, else 0.
        localhost: reach nodes on this machine only, by unicast over 127.0.0.1 (as ROS_LOCALHOST_ONLY=1).
        wait_s: wait this long at most for every topic to have a subscriber before the first message.
    """
    from workbench.play import play as play_bag
    from workbench.ros.dds import participant

    try:
        published = play_bag(bag, participant(domain, localhost), loop=loop, rate=rate, wait_s=wait_s)
    except KeyboardInterrupt:
        return 0
    for topic, n in sorted(published.items()):
        print(f"{topic}: {n} messages")
    return 0


def record(
    source: Source = SourceArgs(scenario="sweep", frames=50),
    out: Path | None = None,
    rig: Path | None = None,
    bag: bool = False,
    colour: Literal["jpeg", "raw"] = "jpeg",
    depth: Literal["16UC1", "32FC1"] = "16UC1",
) -> int:
    """Render a simulator scenario once and save it, so that later runs and benchmarks replay it without rendering
    (or convert a recording or a bag: --replay, --source).

    The workbench's own recording folder (every field of each frame, ground truth included) by default; a ROS bag
    when --out ends in .bag (ROS 1), .mcap or .db3 (a one-file ROS 2 bag, MCAP or sqlite3), or with --bag (a ROS 2
    bag folder): per camera colour, registered depth and CameraInfo, the JointState and /tf_static under the ZED
    ROS 2 wrapper's topics, which `workbench run --source bag:PATH` plays (no ground truth).

    Args:
        source: the frames to record.
        out: recording folder or bag; default recordings/<scenario>-seed<seed>/ (with --bag, a bag folder there).
        rig: the rig the frames come from (the simulator's scene, a bag's cameras; the JointState's joint names are
            its machine's); default: the simulated lab.
        bag: write a ROS 2 bag folder (metadata.yaml + MCAP) at --out whatever its name.
        colour: bag colour images: jpeg (CompressedImage on <topic>/compressed, quality 90) or raw (rgb8, lossless).
        depth: bag depth images: 16UC1 (millimetres) or 32FC1 (metres, lossless).
    """
    from workbench.record import record as record_source

    return record_source(source, out or RECORDINGS / source.label, resolve_rig(rig), bag, colour, depth)


def bench(
    source: Source = SourceArgs(scenario="sweep-7", frames=200),
    warmup: int = 2,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    rig: Path | None = None,
    json: Path | None = None,
    decode_only: bool = False,
    image_branch: bool = False,
) -> int:
    """Profile the pipeline as the paper does: per output frequency and latency, per stage median and p95.

    The frames are rendered (or read) into memory first, so neither rendering nor reading is timed; they are then
    fed back to back. Windows of the last 20 and 200 frames are reported as in the paper when the run is that long.
    With --decode-only, only reading the source is timed instead: per frame wall and CPU time (a bag: read,
    deserialise and decode every camera), passing through the source again until --frames are timed.

    Args:
        source: where the frames come from (--frames: frames to time, after the warm-up ones); the hammer should
            move (sweep, strike-cycle).
        warmup: frames run first and not timed (JIT compilation).
        params: pipeline parameters file under the --pipeline flags; default: the paper's values.
        pipeline: the pipeline's parameters.
        rig: the site's rig file; default: the simulated lab.
        json: also write the figures to this JSON file.
        decode_only: time reading and decoding the source's frames, not the pipeline.
        image_branch: also run the image branch (on its worker, as in `workbench run --image-branch`).
    """
    from workbench.bench import run_bench

    return run_bench(source, pipeline, resolve_rig(rig), warmup, json, decode_only, image_branch)


def grizzly_build(
    source: Source = SourceArgs(scenario="empty", frames=10),
    out: Path | None = None,
    rig: Path | None = None,
    calibration: Path | None = None,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
) -> int:
    """Build the grate model from snapshots of the empty grate and write it as an .npz file (paper, grizzly filter).

    Args:
        source: frames of the empty grate (--frames: how many are fused into the model; a recording's or a bag's
            first ones).
        out: model file to write; default: the rig's grate model (the one the pipeline loads), else grizzly_model.npz
            beside the rig file.
        rig: the site's rig file (its grate: where and how large); default: the simulated lab.
        calibration: robot calibration file (T_base_aux); default: the rig's.
        params: pipeline parameters file under the --pipeline flags (grizzly.voxel_m, grizzly.n_boxes among them).
        pipeline: the pipeline's parameters.
    """
    from pipeline.config import load_robot_calibration
    from workbench.grizzly_build import build_from_source

    site = resolve_rig(rig)
    robot_calibration = load_robot_calibration(calibration) if calibration else site.robot_calibration()
    out = out or site.grate.model or (site.path.parent if site.path else Path.cwd()) / "grizzly_model.npz"
    return build_from_source(source, pipeline, out, site, robot_calibration)


def tune(
    search: Annotated[TuneArgs, tyro.conf.OmitArgPrefixes] = TuneArgs(),
    out: Path | None = None,
    ray: str = "local",
    rig: Path | None = None,
    params: Path | None = None,
    pipeline: PipelineParams = PipelineParams(),
    progress: bool = True,
) -> int:
    """Search the tunable parameters for the best objective on simulated tuning seeds (Ray Tune with Optuna's
    sampler and ASHA's early stopping), then score the best against the defaults on held-out seeds
    (workbench/tune.py); writes best_params.yaml (a --params file), the trials and report.md to --out.

    Args:
        search: what to search, on which seeds, for which objective.
        out: folder for the results; default recordings/tune/<date-time>/.
        ray: the Ray cluster's address; "local": one started for the search on this machine.
        rig: the simulated site's rig file; default: the lab.
        params: pipeline parameters file under the --pipeline flags: the search starts from (and compares with)
            these; default: the paper's values.
        pipeline: the pipeline's parameters.
        progress: show Ray Tune's progress.
    """
    import shlex
    import time

    from workbench.tune import tune_command

    out = out or Path(__file__).resolve().parents[1] / "recordings" / "tune" / time.strftime("%Y%m%d-%H%M%S")
    command = "./wb " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    return tune_command(search, pipeline, rig, out, ray, progress, command)


# A field whose default is None and whose type is a dataclass (the pipeline's workspace, None: the rig's) stays out
# of the flags rather than becoming a choice of subcommands; a parameters file gives it.
CLI_CONFIG = (tyro.conf.AvoidSubcommands,)
COMMANDS = {
    "run": run,
    "play": play,
    "record": record,
    "bench": bench,
    "gui": gui,
    "train-segmenter": train_segmenter,
    "quantise-segmenter": quantise_segmenter,
    "tune": tune,
}
GROUPS = {
    "eval": {
        "self-filter": eval_self_filter,
        "occlusion": eval_occlusion,
        "filters": eval_filters,
        "segmentation": eval_segmentation,
        "poses": eval_poses,
        "pressing": eval_pressing,
        "calibration": eval_calibration,
        "faults": eval_faults,
        "report": eval_report,
    },
    "calibrate": {
        "icp": calibrate_icp,
        "keypoint-dataset": calibrate_keypoint_dataset,
        "keypoints": calibrate_keypoints,
    },
    "grizzly": {"build": grizzly_build},
    "rig": {"new": rig_new},
}


def joined_arg_lines(doc: str) -> str:
    """A Google-style docstring with each `Args:` entry's wrapped lines joined into one line. tyro 1.0 shows a
    function argument's description with its line breaks, mid-sentence in --help (as it does a dataclass field's,
    which `_help_from_field_docstrings` joins)."""
    out: list[str] = []
    args_indent: int | None = None  # the `Args:` line's, while inside that section
    entry_indent: int | None = None  # its entries' first lines'
    for line in doc.splitlines():
        text, indent = line.strip(), len(line) - len(line.lstrip())
        if args_indent is not None and text and indent <= args_indent:
            args_indent = None  # the next section
        if args_indent is None:
            out.append(line)
            if text == "Args:":
                args_indent, entry_indent = indent, None
            continue
        if text and entry_indent is None:
            entry_indent = indent
        if text and entry_indent is not None and indent > entry_indent and out[-1].strip():
            out[-1] = f"{out[-1]} {text}"
        else:
            out.append(line)
    return "\n".join(out)


def _join_arg_lines(commands: list) -> None:
    """Each command's docstring through `joined_arg_lines`, in place, once: tyro reads them when --help is asked."""
    for command in commands:
        if command.__doc__:
            command.__doc__ = joined_arg_lines(inspect.cleandoc(command.__doc__))


def joined_lines(text: str) -> str:
    """`text` with each paragraph's lines joined into one line, paragraphs (blank-line separated) kept apart."""
    return "\n\n".join(" ".join(line.strip() for line in p.splitlines()) for p in re.split(r"\n\s*\n", text.strip()))


def _dataclasses_in(hint: object, found: dict[type, None]) -> None:
    """Every dataclass `hint` names, through `Annotated`, unions and containers, and their fields' types, into
    `found` (insertion-ordered, each once)."""
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if hint in found:
            return
        found[hint] = None
        for field_hint in typing.get_type_hints(hint, include_extras=True).values():
            _dataclasses_in(field_hint, found)
    for arg in typing.get_args(hint):
        _dataclasses_in(arg, found)


def _string_statement(node: ast.stmt) -> str | None:
    """The text of a bare string statement (a docstring), None for any other statement."""
    if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
        return inspect.cleandoc(node.value.value)
    return None


@functools.cache
def _attribute_docstrings(module: str) -> dict[str, dict[str, str]]:
    """Per class of a module, by name, the docstring under each of its annotated attributes. The module's source is
    parsed once: docstring_parser parses it again for every class, a cost every start would pay."""
    docs: dict[str, dict[str, str]] = {}
    for node in ast.walk(ast.parse(inspect.getsource(sys.modules[module]))):
        if isinstance(node, ast.ClassDef):
            docs[node.name] = {
                field.target.id: doc
                for field, below in itertools.pairwise(node.body)
                if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
                if (doc := _string_statement(below)) is not None
            }
    return docs


def _help_from_field_docstrings(commands: list) -> None:
    """Each dataclass field the commands take gets its docstring, lines joined, as tyro's `help` metadata, once.
    tyro 1.0 keeps a field docstring's indented continuation line as a line break, mid-sentence in --help."""
    found: dict[type, None] = {}
    for command in commands:
        for hint in typing.get_type_hints(command, include_extras=True).values():
            _dataclasses_in(hint, found)
    for cls in found:
        docs: dict[str, str] = {}  # an inherited field's docstring is its base's, as tyro reads it
        for base in reversed([c for c in cls.__mro__ if dataclasses.is_dataclass(c)]):
            docs |= _attribute_docstrings(base.__module__).get(base.__name__, {})
        for field in dataclasses.fields(cls):
            if docs.get(field.name) and "help" not in field.metadata:
                field.metadata = types.MappingProxyType({**field.metadata, "help": joined_lines(docs[field.name])})


ALL_COMMANDS = [*COMMANDS.values(), *(f for commands in GROUPS.values() for f in commands.values())]


@functools.cache
def joined_help_texts() -> None:
    """Every command's argument and field docstrings joined for tyro's help, once, in the process that parses a
    command line (`main`): not at import, which every child process the commands start would pay too."""
    _join_arg_lines(ALL_COMMANDS)
    _help_from_field_docstrings(ALL_COMMANDS)


def use_compilation_cache(path: Path = JAX_CACHE_DIR) -> None:
    """Keep JAX's compiled kernels on disk: a run's first frame compiles the pipeline's kernels (the IK, the FK,
    the self-filters, the background model), and a later run loads them instead."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)


def params_file_argument(argv: list[str]) -> Path | None:
    """The file `--params FILE` (or `--params=FILE`) names in `argv`, None without one."""
    for i, arg in enumerate(argv):
        if arg == "--params" and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith("--params="):
            return Path(arg.removeprefix("--params="))
    return None


def takes_pipeline_parameters(command: object) -> bool:
    """Whether a command takes the pipeline's parameters (a `pipeline` argument, over its `--params` file)."""
    return callable(command) and "pipeline" in inspect.signature(command).parameters


def with_pipeline_defaults(commands: dict, params: PipelineParams) -> dict:
    """The commands, those that take the pipeline's parameters with `params` as their default (so that --help shows
    the values in force and each --pipeline flag overrides one of them)."""
    return {
        name: functools.partial(f, pipeline=params) if takes_pipeline_parameters(f) else f
        for name, f in commands.items()
    }


def _command(argv: list[str]) -> object:
    """The command `argv` names (`COMMAND ...` or `GROUP COMMAND ...`), None if it names none."""
    if argv and argv[0] in GROUPS:
        return GROUPS[argv[0]].get(argv[1]) if len(argv) > 1 else None
    return COMMANDS.get(argv[0]) if argv else None


def main(argv: list[str] | None = None) -> None:
    """`workbench COMMAND ...` or `workbench GROUP COMMAND ...` (e.g. `workbench eval occlusion`)."""
    use_compilation_cache()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("workbench").setLevel(logging.INFO)
    argv = sys.argv[1:] if argv is None else argv
    joined_help_texts()
    try:
        # Only a command that runs the pipeline reads its --params file here (`gui --params` names the file its app
        # writes, which need not exist yet).
        path = params_file_argument(argv) if takes_pipeline_parameters(_command(argv)) else None
        params = load_params(path) if path is not None else PipelineParams()
        if argv and argv[0] in GROUPS:
            group = argv[0]
            commands = with_pipeline_defaults(GROUPS[group], params)
            sys.exit(
                tyro.extras.subcommand_cli_from_dict(
                    commands, prog=f"workbench {group}", args=argv[1:], config=CLI_CONFIG
                )
            )
        commands = {**COMMANDS, **{f"{g} {c}": f for g, cmds in GROUPS.items() for c, f in cmds.items()}}
        commands = with_pipeline_defaults(commands, params)
        sys.exit(tyro.extras.subcommand_cli_from_dict(commands, prog="workbench", args=argv, config=CLI_CONFIG))
    except (BagError, ConfigError, DdsError, RecordingError, SourceError) as e:
        # A file or source the user gave that cannot be used (a bag, a parameters or calibration file, a recording):
        # its error names the file and what is wrong, so no traceback.
        print(f"workbench: error: {e}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        # Ctrl-C where a command has no handler of its own (those that do end with their summary): no traceback.
        print("workbench: interrupted", file=sys.stderr)
        sys.exit(130)
