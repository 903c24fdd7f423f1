"""`workbench grizzly build` end to end on the simulator's empty grate, and the committed model it wrote."""

import numpy as np
import pytest

from pipeline.config import GrizzlyFilterParams
from pipeline.geometry import invert, transform_points
from pipeline.grizzly_model import GrizzlyFilter, load_grizzly_model
from workbench.cli import main


def test_cli_builds_a_model_of_the_grate(tmp_path, capsys, rig):
    out = tmp_path / "sub" / "grizzly_model.npz"
    with pytest.raises(SystemExit) as e:
        main(["grizzly", "build", "--frames", "2", "--seed", "1", "--out", str(out)])
    assert e.value.code == 0
    printed = capsys.readouterr().out
    assert "2 snapshots" in printed and "points" in printed and str(out) in printed
    assert [p.name for p in out.parent.iterdir()] == ["grizzly_model.npz"]  # no temporary file left behind
    model = load_grizzly_model(out)
    params = GrizzlyFilterParams()
    assert len(model.box_centres) == params.n_boxes and model.voxel_m == params.voxel_m
    # The model is the grate's top: inside the box filter's footprint, at the top face (z = 0) within stereo noise.
    points = model.points_grizzly
    assert len(points) > 5000
    assert np.all(np.abs(points[:, :2]) <= rig.grate.size_m / 2 + 1e-4)
    assert -0.031 <= points[:, 2].min() and np.median(np.abs(points[:, 2])) < 0.02


def test_committed_model_removes_the_grate_and_keeps_what_is_above_it(rig):
    model = load_grizzly_model(rig.grate.model)
    assert rig.grate.model.stat().st_size < 3e6
    assert len(model.box_centres) == GrizzlyFilterParams().n_boxes
    T_aux_grizzly = invert(rig.T_base_aux) @ rig.grate.T_base_grizzly
    grizzly_filter = GrizzlyFilter(model, T_aux_grizzly)
    on_grate = model.points_grizzly[::7]
    above = on_grate.copy()
    above[:, 2] = model.points_grizzly[:, 2].max() + 0.05
    for method in ("spheres", "boxes"):
        params = GrizzlyFilterParams(method=method)
        assert not grizzly_filter.keep(transform_points(T_aux_grizzly, on_grate), params).any(), method
        assert grizzly_filter.keep(transform_points(T_aux_grizzly, above), params).all(), method
