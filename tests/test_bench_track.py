"""`./mocap bench track` reports what its speed buys: the tracked walk's joint error."""

from metaball_mocap.bench import track_bench


def test_bench_track_reports_the_tracking_error_against_the_walk():
    out = track_bench.tracking(6, 1500, threads=1)
    assert out["frames"] == 6 and out["lost"] == 0
    # the model-made walk from its own skin (5 mm noise, 10 % outliers): the named joints
    # within a few millimetres of the truth (1.6 mm over the benchmark's 100 frames of 4,000)
    assert 0.0 < out["mpjpe_mm"] < 6.0
