"""The whole pipeline on the bundled demo sequence (rendered by synth/): outputs, accuracy
against its ground truth, bad input."""

import json
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

from metaball_mocap import accuracy, pipeline
from metaball_mocap.errors import InputError
from metaball_mocap.solver import body

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "demo"


@pytest.fixture(scope="module")
def demo_result(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_out")
    result = pipeline.run(DEMO, pipeline.Options(frames="0:5", fit_iterations=8))
    return result, out, pipeline.write(result, out)


def test_outputs_are_complete_and_consistent(demo_result):
    result, out, paths = demo_result
    joints = json.loads(Path(paths["joints3d.json"]).read_text())
    assert joints["units"] == "m" and joints["frame_rate"] == result.fps
    assert joints["joint_names"] == list(body.NAMED_JOINTS)
    assert [f["index"] for f in joints["frames"]] == [0, 1, 2, 3, 4]
    for frame in joints["frames"]:
        assert frame["status"] in ("tracked", "recovered", "lost")
        assert np.all(np.isfinite(frame["joints"])) and np.shape(frame["joints"]) == (16, 3)
        visible = np.asarray(frame["visible"])  # per joint: how much of it a camera sees
        assert visible.shape == (16,) and np.all((visible >= 0) & (visible <= 1))
    fitted = body.load_body(paths["body.json"])
    assert fitted.n_primitives > 200                     # the detailed model after the fit
    with np.load(paths["motion.npz"]) as motion:
        assert motion["pose"].shape[0] == 5 and list(motion["frames"]) == [0, 1, 2, 3, 4]
    report = json.loads(Path(paths["report.json"]).read_text())
    assert report["frames"] == 5 and len(report["per_frame"]) == 5
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert report["version"] == manifest["version"]
    assert {"python", "numpy", "numba", "scipy", "opencv"} <= set(report["versions"])
    for frame, row in zip(joints["frames"], report["per_frame"], strict=True):  # the same visibility
        assert row["hidden"] == [n for n, v in zip(joints["joint_names"], frame["visible"], strict=True)
                                 if v < 0.1]
    assert {"capture_ms_per_frame", "tracking_ms_per_frame", "fitting_s"} <= set(report["timings"])
    for cam in result.rig.names:
        assert len(list((out / "overlay" / cam).glob("*.png"))) == 5
    assert (out / "overlay" / "contact_sheet.png").stat().st_size > 1000
    assert (out / "overlay" / "residual.png").stat().st_size > 1000


def test_demo_is_tracked_against_its_ground_truth(demo_result):
    result, _out, paths = demo_result
    assert all(t.status != "lost" for t in result.tracks)
    scores = accuracy.compare_joints(paths["joints3d.json"], DEMO / "ground_truth" / "joints3d.json")
    assert scores["frames"] == 5
    assert scores["mpjpe"] < 0.08, scores
    # split by the result's own "visible" flags: the two parts average to the whole
    f = scores["seen_fraction"]
    assert 0.5 < f <= 1.0
    unseen = scores["mpjpe_unseen"] if f < 1.0 else 0.0
    assert abs(f * scores["mpjpe_seen"] + (1 - f) * unseen - scores["mpjpe"]) < 1e-9


def test_the_second_pass_is_kept_only_where_it_explains_the_data_better(demo_result, monkeypatch):
    """Options.second_pass: the sequence tracked again with the fitted body and fitted again,
    kept only if its data cost (measured with the first fit's weights, data_costs) is lower;
    not on fewer than SECOND_PASS_FRAMES frames.  Both choices: the 12 frames as they come,
    and again with the two costs swapped (which pass these frames favour is incidental)."""
    result, _out, _paths = demo_result
    assert len(result.frames) < pipeline.SECOND_PASS_FRAMES and result.second_pass is None
    options = pipeline.Options(frames="0:12", fit_iterations=10)
    runs = [pipeline.run(DEMO, options)]
    real = pipeline.data_costs
    with monkeypatch.context() as m:
        m.setattr(pipeline, "data_costs", lambda *args: real(*args)[::-1])
        runs.append(pipeline.run(DEMO, options))
    assert {run.second_pass["kept"] for run in runs} == {True, False}
    for run in runs:
        chosen = run.second_pass
        assert chosen["kept"] == (chosen["second_data_cost"] < chosen["first_data_cost"])
        assert pipeline.report(run)["fit"]["second_pass"] == chosen
        assert {"second_tracking_ms_per_frame", "second_fitting_s"} <= set(run.timings)
        kept = (run.fit, run.tracks) if chosen["kept"] else (run.first_fit, run.first_tracks)
        assert run.fit is kept[0] and run.tracks is kept[1] and run.states is kept[0].states
    longer = runs[0]
    # the measure itself: the same states cost the same, the kept fit's states less than
    # its start (the tracking), and the costs are those of each frame's fit problem
    shape = longer.model
    obs = [pipeline._subsample(o, pipeline.Options().fit_points, np.random.default_rng(0))
           for o in longer.observations[:3]]
    same = pipeline.data_costs(shape, obs, longer.states[:3], longer.states[:3])
    assert same[0] == same[1] > 0
    from metaball_mocap.solver import fit

    start = [fit.transfer_state(longer.tracking_model, shape, t.state) for t in longer.tracks[:3]]
    fitted, tracked = pipeline.data_costs(shape, obs, longer.states[:3], start)
    assert fitted < tracked


def test_the_fit_from_the_truth_is_the_floor_of_the_fitted_error(demo_result):
    """bench.accuracy_bench.fit_from_truth: the global fit started at the true poses and body,
    on the pipeline's own observations, fit options and held limbs.  It starts at the truth
    and ends near it (the demo's first 5 frames: 11.3 mm, the left wrist, which no camera sees
    in some of them, 27 mm off), below what the pipeline reaches from its tracking (15.0
    mm; without the tracker's held limbs, the floor's hidden wrist went 65 mm off and the
    sequence 15.5 mm, above the pipeline's once that had learnt the parts' colours)."""
    from metaball_mocap.bench import accuracy_bench

    result, _out, paths = demo_result
    reached = accuracy.compare_joints(paths["joints3d.json"], DEMO / "ground_truth" / "joints3d.json")
    floor = accuracy_bench.fit_from_truth(str(DEMO), result, {"fit_iterations": 8})
    assert floor["start_mpjpe_mm"] < 0.01           # the truth itself
    assert 5.0 < floor["mpjpe_mm"] < 1000 * reached["mpjpe"], (floor, reached["mpjpe"])
    assert floor["seen_mpjpe_mm"] < floor["unseen_mpjpe_mm"]
    assert set(floor["per_joint_mm"]) == set(accuracy.LIMB_JOINTS)
    assert floor["per_joint_mm"]["l_wrist"] == max(floor["per_joint_mm"].values())


def test_frames_outside_the_sequence_are_an_error():
    with pytest.raises(InputError, match="outside the sequence"):
        pipeline.run(DEMO, pipeline.Options(frames="0:100000"))


def test_cli_track_writes_results_and_reports_bad_input(tmp_path):
    mocap = str(ROOT / "mocap")
    done = subprocess.run([mocap, "track", str(DEMO), "--out", str(tmp_path / "o"), "--frames", "0:2",
                           "--no-fit", "--quiet"], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "o" / "joints3d.json").is_file() and "joints3d.json" in done.stdout
    for name in ("result.blend", "result.glb", "result.fbx"):       # written through Blender
        assert (tmp_path / "o" / name).stat().st_size > 1000, name
    bad = subprocess.run([mocap, "track", str(tmp_path / "nowhere"), "--out", str(tmp_path / "p"), "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "nowhere" in bad.stderr and "Traceback" not in bad.stderr


def test_automatic_initialisation_finds_an_upright_subject_on_the_demo():
    """No init.json: the automatic initialisation (orientation and scale from the point
    cloud, facing from the first frames) puts frame 0's limb joints within 10 cm of the
    truth, facing the right way (the criteria of ./mocap bench accuracy's auto_init)."""
    from metaball_mocap.bench import accuracy_bench

    result = pipeline.run(DEMO, pipeline.Options(frames="0:6", init_file="auto", fit=False))
    assert result.initialisation["method"] == "automatic"
    truth, names = accuracy_bench.truth_joints(DEMO)
    state = result.tracks[0].state
    error, facing = accuracy_bench.initialisation_error(result.tracking_model, state, truth[0], names)
    assert error < accuracy_bench.AUTO_INIT_MAX_ERROR, error
    assert facing < accuracy_bench.AUTO_INIT_MAX_FACING, facing


def test_init_file_gives_the_demo_subjects_proportions():
    """The demo's init.json (its true frame-0 joints + 4 mm noise per axis): one global
    scale leaves its hips 4 % too wide and its upper arms 3.7 % too short (the subject's
    proportions are not the model's); initial_state's per-segment estimate
    (joint_fit.fit_pose_and_proportions) puts every bone the accuracy bench scores within
    1.5 % of ground_truth/body.json."""
    from metaball_mocap.bench import accuracy_bench
    from metaball_mocap.capture import sequence
    from metaball_mocap.solver import joint_fit
    from metaball_mocap.solver.state import StateLayout

    model = body.default_body("tracking")
    layout = StateLayout(model)
    truth = {p["name"]: p["value"] for p in json.loads((DEMO / "ground_truth" / "body.json").read_text())[
        "skeleton_parameters"]}
    warnings = []
    x, info = pipeline.initial_state(model, sequence.open(str(DEMO)), [], str(DEMO / "init.json"), warnings)
    assert info["method"] == "file" and not warnings
    scaled, _ = joint_fit.fit_pose_to_joints(model, layout.default_state(), {
        n: v for n, v in json.loads((DEMO / "init.json").read_text())["points3d"].items()},
        free="pose+scale", init_root=True)

    def error(state, name):
        return abs(state[layout.index(f"skeleton.{name}")] / truth[name] - 1)

    assert error(scaled, "hip_width") > 0.035 and error(scaled, "upper_arm_length") > 0.03
    assert max(error(x, b) for b in accuracy_bench.BONES) < 0.015


def test_bench_sequence_at_a_working_resolution(tmp_path, monkeypatch):
    """A bench sequence listed in WORKING_SCALE gets SEQ/capture.toml with its working_scale,
    which capture.sequence.open then reads (the 1080x1920 ring runs at 540x960)."""
    import shutil

    from metaball_mocap.bench import accuracy_bench
    from metaball_mocap.capture import sequence

    monkeypatch.setattr(accuracy_bench, "CACHE", str(tmp_path))
    monkeypatch.setitem(accuracy_bench.SEQUENCES, "demo_hd", dict(motion="walk", frames=(0, 2)))
    monkeypatch.setitem(accuracy_bench.WORKING_SCALE, "demo_hd", 0.5)
    folder, _ = accuracy_bench.sequence_folder("demo_hd", False)
    shutil.copytree(DEMO, folder)  # already "rendered": sequence() must not render it again
    assert accuracy_bench.sequence("demo_hd", False) == folder
    seq = sequence.open(folder)
    assert seq.working_scale == 0.5
    full = sequence.open(DEMO)
    cam = seq.cameras[0]
    assert seq.image(cam, 0).shape[:2] == tuple(round(0.5 * v) for v in full.image(cam, 0).shape[:2])
