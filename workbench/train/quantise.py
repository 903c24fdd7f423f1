"""`workbench quantise-segmenter`: the image branch's RockNet as an int8 ONNX graph, calibrated on simulator frames.

onnxruntime's static quantisation (QDQ format, int8 weights per output channel, uint8 activations) with activation
ranges from the calibration frames' own inputs. The first convolution stays in float: its input is the normalised
RGB-D image itself, and quantising it cost the masks 4 points of AP50 and miscounted rocks, where the rest in int8
costs ~0.02 of AP50:95 (docs/experiments/performance.md). The graph records the SHA-256 of the weights it came from,
so that `image_segmentation.runtime onnxruntime-int8` refuses it beside other weights.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from workbench.files import write_bytes_atomic
from workbench.train.sim_data import TRAIN_SEEDS, sim_config


def calibration_inputs(rig_path: Path | None, weights: Path, configs: int, families: tuple[str, ...]) -> list:
    """The network's normalised inputs, (cameras, C, S, S) float32 per frame, of simulator training configs
    `TRAIN_SEEDS[0]`.. (never an evaluation seed), as the image branch makes them on `rig_path`'s site."""
    from pipeline.config import PipelineParams
    from pipeline.image_segmentation import model_inputs
    from pipeline.rock_model import RockNetModel, normalise
    from workbench.pipelines import make_pipeline, resolve_rig
    from workbench.sim.physics import UnsettledLayoutError
    from workbench.sim.source import SimSource
    from workbench.train.sim_data import SIM_FRAMES

    site = resolve_rig(rig_path)
    params = make_pipeline(site).effective_params(PipelineParams()).image_segmentation
    model = RockNetModel(weights, runtime="torch")
    batches = []
    for seed in range(TRAIN_SEEDS[0], TRAIN_SEEDS[0] + configs):
        scenario, indices = sim_config(seed)
        try:
            source = SimSource(scenario, SIM_FRAMES, seed, site, families[seed % len(families)])
        except UnsettledLayoutError:
            continue
        for index in indices:
            _, inputs, depth_m = model_inputs(source.frame(index), model, params)
            batches.append(normalise(inputs, depth_m).numpy())
    return batches


def quantised_graph(float_graph: bytes, batches: list, weights_sha256: str) -> bytes:
    """`float_graph` statically quantised to int8 with activation ranges from `batches`, its metadata naming the
    weights it came from."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from pipeline.rock_model import INT8_WEIGHTS_KEY

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._batches: Iterator = iter(batches)

        def get_next(self) -> dict | None:
            batch = next(self._batches, None)
            return None if batch is None else {"input": batch}

    with tempfile.TemporaryDirectory() as tmp:
        float_path, prepared, out = Path(tmp, "float.onnx"), Path(tmp, "prepared.onnx"), Path(tmp, "int8.onnx")
        float_path.write_bytes(float_graph)
        quant_pre_process(str(float_path), str(prepared))
        graph = onnx.load(str(prepared)).graph
        inputs = {i.name for i in graph.input}
        first_convs = [n.name for n in graph.node if n.op_type == "Conv" and n.input[0] in inputs]
        quantize_static(
            str(prepared),
            str(out),
            Reader(),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            nodes_to_exclude=first_convs,
        )
        model = onnx.load(str(out))
    entry = model.metadata_props.add()
    entry.key, entry.value = INT8_WEIGHTS_KEY, weights_sha256
    return model.SerializeToString()


def quantise_segmenter(
    weights: Path | None = None,
    configs: int = 16,
    rig: Path | None = None,
    rock_families: tuple[str, ...] = ("rounded", "blocky"),
    out: Path | None = None,
) -> int:
    """Quantise the image branch's RockNet to int8 for `--pipeline.image-segmentation.runtime onnxruntime-int8`.

    Args:
        weights: RockNet weights; default: the shipped ones (pipeline/assets/rock_segmenter.pt).
        configs: simulator training configs whose frames calibrate the activations' ranges (seeds from 100, never
            an evaluation seed).
        rig: the site whose simulator renders them (its cameras and ROIs); default: the simulated lab.
        rock_families: the simulated rocks' shape families, cycled over the configs' seeds.
        out: graph to write; default: beside the weights as <stem>.int8.onnx (where the runtime looks for it).
    """
    from pipeline.image_segmentation import DEFAULT_WEIGHTS
    from pipeline.rock_model import int8_graph_path, load_model, onnx_graph, weights_digest

    weights = weights or DEFAULT_WEIGHTS
    if not weights.is_file():
        print(f"quantise-segmenter: {weights} does not exist")
        return 2
    if configs < 1 or not rock_families:
        print("quantise-segmenter: --configs must be at least 1 and --rock-families name at least one family")
        return 2
    t0 = time.perf_counter()
    batches = calibration_inputs(rig, weights, configs, rock_families)
    if not batches:
        print(f"quantise-segmenter: none of the {configs} configs gave a frame to calibrate on")
        return 1
    net = load_model(weights)
    graph = quantised_graph(onnx_graph(net, net.config.in_channels), batches, weights_digest(weights))
    out = out or int8_graph_path(weights)
    write_bytes_atomic(out, graph)
    frames = len(batches)
    print(f"{out}: int8 graph calibrated on {frames} frames of {configs} configs ({time.perf_counter() - t0:.0f} s)")
    return 0
