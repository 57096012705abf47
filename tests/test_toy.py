"""The toy study: Scenario reader vs generator, rasteriser geometry, model sizes, a sweep on the real scenario."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest

torch = pytest.importorskip("torch")

from tsfreq.training.harness.config import TrainProtocol  # noqa: E402
from tsfreq.training.toy.model import ToyBEVNet, parameter_count  # noqa: E402
from tsfreq.training.toy.motion import motion_statistics  # noqa: E402
from tsfreq.training.toy.raster import CHANNELS, MapSegments, RasterSpec, RenderNoise, rasterise  # noqa: E402
from tsfreq.training.toy.scenario import MapFeature, Scenario, Track, read_scenarios  # noqa: E402
from tsfreq.training.toy.study import (  # noqa: E402
    TOY_HZ,
    ToyOptions,
    plans,
    prepare,
    quick_options,
    run_protocol,
    run_toy,
    toy_verdict,
)
from tsfreq.training.toy.synthetic import generate_scenario, generate_shard  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_SCENARIO = SHARED / "data" / "waymo" / "motion_data_one_scenario.tfrecord"


def test_the_reader_round_trips_generated_scenarios(tmp_path: Path) -> None:
    path = generate_shard(tmp_path / "s.tfrecord", 3, seed=5)
    read = list(read_scenarios(path))
    assert len(read) == 3
    for got, seed in zip(read, range(5, 8), strict=True):
        want = generate_scenario(seed)
        assert got.scenario_id == want.scenario_id and got.sdc_track_index == 0 and got.current_time_index == 10
        np.testing.assert_array_equal(got.timestamps, want.timestamps)
        assert [t.id for t in got.tracks] == [t.id for t in want.tracks]
        for a, b in zip(got.tracks, want.tracks, strict=True):
            assert a.object_type == b.object_type
            np.testing.assert_array_equal(a.valid, b.valid)
            np.testing.assert_array_equal(a.states[:, :3], b.states[:, :3])  # doubles: exact
            np.testing.assert_allclose(a.states[:, 3:], b.states[:, 3:], rtol=1e-6, atol=1e-5)  # floats
        assert [(f.id, f.kind, f.type) for f in got.map_features] == [(f.id, f.kind, f.type) for f in want.map_features]
        for a, b in zip(got.map_features, want.map_features, strict=True):
            np.testing.assert_array_equal(a.points, b.points)


def test_generated_scenarios_have_plausible_kinematics() -> None:
    s = generate_scenario(1)
    assert len(s.timestamps) == 91 and 0.09 < np.diff(s.timestamps).mean() < 0.11
    assert {f.kind for f in s.map_features} == {"lane", "road_line", "road_edge"}
    for track in s.tracks:
        xy = track.states[track.valid, :2]
        if len(xy) > 2:
            speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.1
            assert speed.max() < 25.0


def _box_scenario() -> Scenario:
    states = np.zeros((2, 9))
    states[:, 3:5] = (1.0, 1.0)
    ego = states.copy()
    ego[:, 6] = np.pi / 2  # heading north: ego x is world +y
    ahead, left = states.copy(), states.copy()
    ahead[:, 0:2] = (0.0, 10.0)  # 10 m in front of the ego
    left[:, 0:2] = (-6.0, 0.0)  # 6 m to its left
    valid = np.ones(2, dtype=bool)
    lane = MapFeature(1, "lane", np.array([[4.0, -100.0, 0.0], [4.0, 100.0, 0.0]]))  # 4 m to the ego's right
    return Scenario("boxes", np.array([0.0, 0.1]),
                    [Track(1, 1, ego, valid), Track(2, 1, ahead, valid), Track(3, 1, left, valid)], [lane])


def test_the_rasteriser_puts_agents_and_lanes_where_expected() -> None:
    scenario = _box_scenario()
    spec = RasterSpec(size=64, m_per_px=1.0, ego_row=48)
    image = rasterise(scenario, MapSegments(scenario), 0, (0.0, 0.0, np.pi / 2), spec)
    agents = image[CHANNELS.index("agents")]
    assert agents[48, 32] == 1.0  # the ego
    assert agents[48 - 10, 32] == 1.0  # 10 m ahead: 10 rows up
    assert agents[48, 32 - 6] == 1.0  # 6 m left: 6 columns left
    assert agents.sum() <= 3 * 4  # 1 m boxes cover at most 2 x 2 pixels each
    lanes = image[CHANNELS.index("lanes")]
    assert lanes[:, 32 + 4].all() and lanes.sum() == 64  # a full-height line 4 columns right


def test_render_noise_is_reproducible_and_moves_the_whole_world() -> None:
    scenario = _box_scenario()
    seg, pose = MapSegments(scenario), (0.0, 0.0, np.pi / 2)
    noise = RenderNoise(background=0.0, jitter_m=3.0, jitter_rad=0.0)
    a = rasterise(scenario, seg, 0, pose, noise=noise, rng=np.random.default_rng(1))
    b = rasterise(scenario, seg, 0, pose, noise=noise, rng=np.random.default_rng(1))
    clean = rasterise(scenario, seg, 0, pose)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, clean) and a.sum() == pytest.approx(clean.sum(), abs=8)
    noisy = rasterise(scenario, seg, 0, pose, noise=RenderNoise.at_level(1.0), rng=np.random.default_rng(2))
    assert 0.4 < float(noisy.std()) < 0.7


def test_model_widths_have_the_studys_parameter_counts() -> None:
    counts = {w: parameter_count(w) for w in (16, 48, 64)}
    assert counts == {16: 290_892, 48: 2_577_516, 64: 4_573_308}  # ~0.3 M, 2.6 M, 4.7 M


def test_sampling_keeps_anchors_every_one_over_f_seconds(tmp_path: Path) -> None:
    options = replace(quick_options(tmp_path), synthetic_count=1, hz=(2.0, 5.0, 10.0))
    data = prepare(options)
    for hz in (2.0, 5.0, 10.0):
        steps = {}
        for s, step in data.train[hz]:
            steps.setdefault(s, []).append(step)
        gaps = {g for v in steps.values() for g in np.diff(v)}
        assert gaps == {round(10 / hz)}
    assert set(data.train[2.0]) <= set(data.train[10.0])  # a kept anchor is kept at every frequency it falls on
    assert all(data.dropped[hz] > 0 for hz in (2.0, 5.0, 10.0))  # anchors without history or future are dropped
    assert data.run_data(10.0, options.future_steps).train_dropped == data.dropped[10.0]


@pytest.mark.skipif(not REAL_SCENARIO.is_file(), reason="../shared/data/waymo is not available")
def test_the_toy_sweep_runs_on_the_real_scenario(tmp_path: Path) -> None:
    scenario = next(read_scenarios(REAL_SCENARIO))  # val at 2 Hz here only to keep the test short
    assert len(scenario.tracks) == 83 and len(scenario.timestamps) == 91
    options = replace(quick_options(tmp_path), scenarios=(REAL_SCENARIO,), widths=(16,), hz=(2.0, 5.0),
                      val_hz=2.0, protocol=TrainProtocol(lr=1e-3, batch_size=32, steps=4))
    _, data = run_toy(options, show_progress=False)
    assert data.dataset == "waymo-motion" and data.sequences["train"] > 0 and data.sequences["val"] > 0
    results = pl.read_parquet(tmp_path / "results.parquet").filter(pl.col("schedule") != "baseline")
    assert results.height == 2 and results["ade_3s"].is_finite().all()
    assert results["ade_5s"].is_null().all()  # the toy's future is 3 s
    best = pl.read_csv(tmp_path / "report" / "best.csv")
    assert best["model"].to_list() == ["toy-bev@w16"]
    again, _ = run_toy(options, show_progress=False)
    assert again.ran == [] and len(again.skipped) == 2


def test_the_default_study_sweeps_the_studys_frequencies(tmp_path: Path) -> None:
    options = ToyOptions(out=tmp_path)
    assert options.hz == TOY_HZ == (2.0, 4.0, 6.0, 7.0, 8.0, 9.0, 10.0) and options.widths == (16, 48, 64)


@pytest.mark.skipif(not REAL_SCENARIO.is_file(), reason="../shared/data/waymo is not available")
def test_synthetic_scenarios_match_the_real_scenarios_motion_statistics() -> None:
    real = motion_statistics(read_scenarios(REAL_SCENARIO))
    synthetic = motion_statistics(generate_scenario(seed) for seed in range(4))
    for key in ("agents", "vehicles", "moving_vehicles"):
        assert synthetic[key] == pytest.approx(real[key], rel=0.1), key
    for key, tolerance in (("speed_p50", 2.0), ("speed_p90", 2.0), ("accel_p10", 0.5), ("accel_p90", 0.5),
                           ("curvature_p90", 0.005)):
        assert abs(synthetic[key] - real[key]) < tolerance, (key, synthetic[key], real[key])


def test_an_untrained_residual_model_is_constant_velocity() -> None:
    model = ToyBEVNet(16, future_steps=3)
    history = torch.zeros(2, 11, 4)
    history[:, -1, 2:4] = torch.tensor([[10.0, 0.0], [0.0, -2.0]])
    out = model({"bev": torch.randn(2, 6, 32, 32), "history": history})["trajectory"]
    torch.testing.assert_close(out[0], torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]))
    torch.testing.assert_close(out[1], torch.tensor([[0.0, -0.2], [0.0, -0.4], [0.0, -0.6]]))
    assert parameter_count(16, residual=False) == parameter_count(16)


def test_the_step_schedule_gives_every_frequency_the_same_updates_and_epochs_do_not(tmp_path: Path) -> None:
    options = replace(quick_options(tmp_path), synthetic_count=1)
    data = prepare(options)
    steps = {p.hz: p.steps for p in plans(options, data)}
    assert set(steps.values()) == {options.protocol.steps}
    epochs = replace(options, schedule="epochs", epochs=2.0)
    assert run_protocol(epochs).steps is None
    assert {p.epochs for p in plans(epochs, data)} == {2.0}
    assert len(data.holdout) > 0 and not set(data.holdout) & set(data.val)  # early stopping never sees val
    assert not set(data.holdout) & {a for anchors in data.train.values() for a in anchors}


def test_the_verdict_says_whether_the_papers_shift_is_reproduced() -> None:
    def best(hz: dict[int, float], tie: bool = False) -> pl.DataFrame:
        return pl.DataFrame([{"model": f"toy-bev@w{w}", "best_hz": f, "tie": tie} for w, f in hz.items()])

    assert toy_verdict(best({16: 7.0, 48: 9.0, 64: 10.0}))[0].startswith("reproduced:")
    assert "nominally" in toy_verdict(best({16: 7.0, 48: 9.0, 64: 10.0}, tie=True))[0]
    assert toy_verdict(best({16: 4.0, 48: 8.0, 64: 10.0}))[0].startswith("not reproduced exactly")
    assert toy_verdict(best({16: 10.0, 48: 6.0, 64: 2.0}))[0].startswith("not reproduced:")
