"""AutoVLA end to end on CPU: codebook round trips, the SFT collator's answer-only labels, one optimisation
step of the tiny Qwen2.5-VL model, generation to 10 poses and ADE/FDE, malformed-generation scoring, and a
sweep with the cpu preset beside e2edriver plus its report."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lanes import examples

os.environ["HF_HUB_OFFLINE"] = "1"  # nothing is ever fetched from a hub
os.environ["TRANSFORMERS_OFFLINE"] = "1"

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("tokenizers")

from typer.testing import CliRunner  # noqa: E402

from tsfreq.errors import OptionError  # noqa: E402
from tsfreq.io import file_sha256  # noqa: E402
from tsfreq.manifests.builder import BuildOptions, build_manifests  # noqa: E402
from tsfreq.training.autovla import codebook as cb  # noqa: E402

PAVE_TRAIN = "dataset=pave/model=autovla/split=train/hz=10"
PAVE_VAL = "dataset=pave/model=autovla/split=val/hz=10"


@pytest.fixture(autouse=True)
def _one_thread() -> Any:
    """One intra-op thread: the models are tiny, and on shared cores torch's thread pool spins."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def manifests(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("autovla-manifests")
    build_manifests(BuildOptions(dataset="pave", hz=[2.0, 10.0], out=out, models=["autovla", "e2edriver"],
                                 val_hz=10.0))
    return out


@pytest.fixture(scope="module")
def codebook_file(manifests: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A 256-token codebook from the bundled PAVE train futures (k-means: the sample has ~1200 primitives)."""
    book = cb.build_from_partitions([manifests / PAVE_TRAIN], cb.BuildOptions(tokens=256))
    path = book.save(tmp_path_factory.mktemp("codebook") / "codebook.parquet")
    return path, book.content_hash


# --------------------------------------------------------------------------- hand-made trajectories


def _rollout(speed: float, yaw_rate: float, accel: float, steps: int = 10, dt: float = 0.5) -> np.ndarray:
    """Poses at dt steps of a unicycle integrated finely (speed clipped at 0: a stopping car stays stopped)."""
    fine = 0.01
    x = y = h = 0.0
    v = speed
    out = []
    for i in range(1, int(round(steps * dt / fine)) + 1):
        x += v * np.cos(h) * fine
        y += v * np.sin(h) * fine
        h += (yaw_rate if v > 0 else 0.0) * fine
        v = max(0.0, v + accel * fine)
        if i % int(round(dt / fine)) == 0:
            out.append((x, y, h))
    return np.array(out)


def _family(rng: np.random.Generator, n: int) -> np.ndarray:
    speeds = rng.uniform(0, 20, n)
    yaw = rng.uniform(-0.3, 0.3, n) * (rng.random(n) < 0.6)
    accel = rng.uniform(-4, 2, n)
    return np.stack([_rollout(s, w, a) for s, w, a in zip(speeds, yaw, accel, strict=True)])


HAND_MADE = {
    "straight": _rollout(12.3, 0.0, 0.0),
    "turning": _rollout(8.0, 0.2, 0.0),
    "stopping": _rollout(10.0, 0.0, -3.0),
    "standing": _rollout(0.0, 0.0, 0.0),
}


def test_densify_is_exact_on_a_constant_velocity_line_and_keeps_the_true_poses() -> None:
    future = HAND_MADE["straight"][None]
    dense = cb.densify(future)
    assert dense.shape == (1, 51, 3)
    np.testing.assert_allclose(dense[0, :, 0], np.arange(51) * 0.1 * 12.3, atol=1e-9)
    np.testing.assert_allclose(dense[0, 5::5], future[0], atol=1e-12)  # the 0.5 s poses are kept exactly


@settings(max_examples=examples(60), deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=6, max_size=6), st.floats(-3.1, 3.1), st.floats(-3.1, 3.1))
def test_placing_a_pose_and_reading_it_back_is_the_identity(xy: list[float], h1: float, h2: float) -> None:
    base = np.array([xy[0], xy[1], h1])
    local = np.array([[xy[2], xy[3], h2], [xy[4], xy[5], -h2]])
    np.testing.assert_allclose(cb.relative(base, cb.compose(base, local)), local, atol=1e-9)


@settings(max_examples=examples(40), deadline=None)
@given(st.floats(0, 25), st.floats(-0.4, 0.4), st.floats(-4, 2))
def test_densified_sub_poses_pass_through_every_true_pose(speed: float, yaw: float, accel: float) -> None:
    future = _rollout(speed, yaw, accel)[None]
    dense = cb.densify(future)
    np.testing.assert_allclose(dense[0, 5::5, :2], future[0, :, :2], atol=1e-9)
    np.testing.assert_allclose(np.cos(dense[0, 5::5, 2] - future[0, :, 2]), 1.0, atol=1e-9)
    prims = cb.primitives(future)
    assert prims.shape == (10, 6, 3)
    np.testing.assert_allclose(prims[:, 0], 0.0, atol=1e-9)  # each primitive starts at its own origin


def test_hand_made_straight_turning_and_stopping_round_trip_within_half_a_metre() -> None:
    book = cb.build(_family(np.random.default_rng(0), 400), cb.BuildOptions(tokens=512))
    assert len(book) == 512 and book.header["mode"].startswith("k-means")
    for name, future in HAND_MADE.items():
        errors = cb.reconstruction_errors(book, future[None])
        assert errors["fde_5s"] < 0.5, (name, errors)
        assert errors["ade_3s"] < 0.3, (name, errors)
    tokens = book.encode(HAND_MADE["standing"][None])
    assert (tokens == 0).all()  # token 0 is the zero motion
    np.testing.assert_allclose(book.decode(tokens), 0.0, atol=1e-12)


def test_manifest_futures_round_trip_within_the_stated_bounds(manifests: Path,
                                                              codebook_file: tuple[Path, str]) -> None:
    train = cb.read_futures(manifests / PAVE_TRAIN)
    everything = cb.build(train.futures, cb.BuildOptions(tokens=2048))
    assert everything.header["tokens"] < 2048 and "fewer" in everything.header["mode"]  # small data: all distinct
    exact = cb.reconstruction_errors(everything, train.futures)
    assert exact["max_fde_5s"] < 1e-6  # every primitive is a token: the closed loop reproduces the futures
    book = cb.load(codebook_file[0])
    on_train = cb.reconstruction_errors(book, train.futures)
    assert on_train["ade_5s"] < 0.2 and on_train["fde_5s"] < 0.3
    on_val = cb.evaluate_partitions(book, [manifests / PAVE_VAL])[0]
    assert on_val["samples"] == 45 and on_val["ade_5s"] < 1.0 and on_val["fde_5s"] < 1.5


def test_a_build_is_deterministic_and_bounds_its_input_by_a_seeded_subsample() -> None:
    futures = _family(np.random.default_rng(3), 120)
    options = cb.BuildOptions(tokens=64, max_primitives=500)
    first, again = cb.build(futures, options), cb.build(futures, options)
    assert first.content_hash == again.content_hash
    assert first.header["futures"] == 120 and first.header["futures_used"] == 50
    other = cb.build(futures, cb.BuildOptions(tokens=64, max_primitives=500, seed=1))
    assert other.content_hash != first.content_hash


def test_medoids_pick_the_member_nearest_each_centre() -> None:
    x = np.array([[0.0], [1.0], [1.2], [10.0], [11.0], [30.0]])
    labels = np.array([0, 0, 0, 1, 1, 2])
    centres = np.array([[0.9], [10.6], [30.0]])
    assert cb.medoids(x, labels, centres).tolist() == [1, 4, 5]


def test_the_codebook_file_is_checked_by_content_hash(codebook_file: tuple[Path, str], tmp_path: Path) -> None:
    path, digest = codebook_file
    book = cb.load(path, digest[:16])
    assert book.content_hash == digest
    with pytest.raises(cb.CodebookError, match="not the expected"):
        cb.load(path, "0" * 16)
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    xs = table.column("x").to_pylist()
    xs[3][2] += 0.5
    altered = table.set_column(table.schema.get_field_index("x"), "x", [xs])
    pq.write_table(altered.replace_schema_metadata(table.schema.metadata), tmp_path / "altered.parquet")
    with pytest.raises(cb.CodebookError, match="does not match"):
        cb.load(tmp_path / "altered.parquet")


def test_each_primitive_is_six_sub_poses_a_tenth_of_a_second_apart_in_its_start_pose_frame() -> None:
    straight = cb.primitives(HAND_MADE["straight"][None])
    np.testing.assert_allclose(straight[:, :, 0], np.tile(np.arange(6) * 0.1 * 12.3, (10, 1)), atol=1e-9)
    np.testing.assert_allclose(straight[:, :, 1:], 0.0, atol=1e-9)
    future = HAND_MADE["turning"]
    prims = cb.primitives(future[None])
    starts = np.concatenate([np.zeros((1, 3)), future[:-1]])
    # each primitive ends where the next true pose lies, seen from the step's start pose
    np.testing.assert_allclose(prims[:, -1], cb.relative(starts, future), atol=1e-9)
    assert np.abs(prims[5:, -1, 2]).max() > 0.05  # the turn is in the headings, not only the positions


def test_box_corners_are_a_4_8_by_2_0_m_box_turned_with_the_heading() -> None:
    corners = cb.contours(np.array([[[1.0, 2.0, np.pi / 2]]])).reshape(4, 2)
    expected = {(0.0, 4.4), (2.0, 4.4), (2.0, -0.4), (0.0, -0.4)}  # 4.8 m along +y, 2.0 m across
    assert {tuple(np.round(c, 9) + 0.0) for c in corners} == expected
    # a heading of pi and of -pi is the same box
    np.testing.assert_allclose(cb.contours(np.array([[[0.0, 0.0, np.pi]]])),
                               cb.contours(np.array([[[0.0, 0.0, -np.pi]]])), atol=1e-12)


def _straight(step_m: float, sideways_m: float = 0.0, end_heading: float = 0.0) -> np.ndarray:
    u = np.arange(6) / 5
    return np.stack([u * step_m, sideways_m * np.sin(np.pi * u), u * end_heading], axis=-1)


def test_tokens_are_matched_by_the_whole_box_contour_not_the_end_point() -> None:
    # three tokens ending at the same point: a detour, one that turns the box, and the straight move
    book = cb.Codebook(np.stack([_straight(5.0, sideways_m=1.0), _straight(5.0, end_heading=1.2), _straight(5.0)]))
    future = _rollout(10.0, 0.0, 0.0)  # 5 m per 0.5 s, straight
    assert book.encode(future[None]).tolist() == [[2] * 10]


def test_encoding_is_closed_loop_so_the_error_does_not_accumulate() -> None:
    book = cb.Codebook(np.stack([_straight(0.0), _straight(5.0), _straight(7.0)]))
    future = _rollout(12.6, 0.0, 0.0)[None]  # 6.3 m per step: between the two moves
    tokens = book.encode(future)
    assert set(tokens[0].tolist()) == {1, 2}  # the closed loop alternates to stay on the track
    decoded = book.decode(tokens)
    assert np.abs(decoded[0, :, 0] - future[0, :, 0]).max() < 1.5
    open_loop = book.nearest(cb.contours(cb.primitives(future))).reshape(1, -1)  # each step alone: always 7 m
    assert np.abs(book.decode(open_loop)[0, -1, 0] - future[0, -1, 0]) > 6.0
    # on a learned codebook too, the closed loop beats step-by-step matching by a wide margin
    drives, held_out = _family(np.random.default_rng(0), 300), _family(np.random.default_rng(1), 100)
    learned = cb.build(drives, cb.BuildOptions(tokens=128))
    closed = cb.reconstruction_errors(learned, held_out)["fde_5s"]
    steps = learned.nearest(cb.contours(cb.primitives(held_out))).reshape(len(held_out), -1)
    open_fde = float(np.linalg.norm(learned.decode(steps)[:, -1, :2] - held_out[:, -1, :2], axis=-1).mean())
    assert closed < 0.6 * open_fde, (closed, open_fde)


def test_headings_that_wrap_past_pi_round_trip_exactly() -> None:
    u_turn = _rollout(5.0, 0.9, 0.0)  # 4.5 rad of heading over 5 s
    wrapped = u_turn.copy()
    wrapped[:, 2] = cb.wrap_angle(u_turn[:, 2])
    assert wrapped[:, 2].min() < -2.0  # it does wrap
    book = cb.build(wrapped[None], cb.BuildOptions(tokens=64))  # tiny data: every primitive is a token
    assert cb.reconstruction_errors(book, wrapped[None])["max_fde_5s"] < 1e-6
    assert book.encode(wrapped[None]).tolist() == book.encode(u_turn[None]).tolist()
    np.testing.assert_allclose(np.cos(book.decode(book.encode(wrapped[None]))[0, :, 2] - u_turn[:, 2]), 1.0,
                               atol=1e-9)


def test_tiny_data_gives_a_codebook_of_what_there_is() -> None:
    standing = cb.build(HAND_MADE["standing"][None], cb.BuildOptions(tokens=2048))
    assert len(standing) == 1 and standing.header["tokens_requested"] == 2048
    assert standing.encode(HAND_MADE["standing"][None]).tolist() == [[0] * 10]
    one = cb.build(HAND_MADE["stopping"][None], cb.BuildOptions(tokens=2048))
    assert 2 <= len(one) <= 11 and "fewer" in one.header["mode"]
    assert cb.reconstruction_errors(one, HAND_MADE["stopping"][None])["max_fde_5s"] < 1e-6
    with pytest.raises(cb.InputError, match="no futures"):
        cb.build(np.zeros((0, 10, 3)))
    empty = cb.reconstruction_errors(one, np.zeros((0, 10, 3)))
    assert empty["samples"] == 0 and np.isnan(empty["ade_5s"])


def test_futures_at_another_step_are_refused_with_a_named_error() -> None:
    with pytest.raises(OptionError, match=r"0\.5 s"):
        cb.build(HAND_MADE["straight"][None], step_s=1.0)
    book = cb.build(HAND_MADE["straight"][None])
    with pytest.raises(OptionError, match=r"0\.5 s"):
        book.encode(HAND_MADE["straight"][None], step_s=0.25)


def _tamper(table: Any, how: str) -> Any:
    import pyarrow as pa

    meta = table.schema.metadata
    header = json.loads(meta[b"tsfreq.codebook"])
    if how == "header not json":
        return table.replace_schema_metadata({b"tsfreq.codebook": b"{not json"})
    if how == "header a list":
        return table.replace_schema_metadata({b"tsfreq.codebook": b"[1, 2]"})
    if how == "column missing":
        return table.drop(["heading"]).replace_schema_metadata(meta)
    if how == "null pose":
        xs = table.column("x").to_pylist()
        xs[0] = None
        return table.set_column(1, "x", pa.array(xs, type=table.schema.field("x").type)).replace_schema_metadata(meta)
    if how == "short rows":
        xs = pa.array([r[:5] for r in table.column("x").to_pylist()], type=pa.list_(pa.float64()))
        return table.set_column(1, "x", xs).replace_schema_metadata(meta)
    if how == "no rows":
        return table.slice(0, 0).replace_schema_metadata(meta)
    if how == "step changed":
        header["future_step_s"] = 1.0
    elif how == "format changed":
        header["format"] = "tsfreq-action-codebook/0"
    return table.replace_schema_metadata({b"tsfreq.codebook": json.dumps(header).encode()})


@pytest.mark.parametrize("how", ["header not json", "header a list", "column missing", "null pose", "short rows",
                                 "no rows", "step changed", "format changed"])
def test_a_tampered_codebook_file_is_a_named_error(codebook_file: tuple[Path, str], tmp_path: Path,
                                                   how: str) -> None:
    import pyarrow.parquet as pq

    target = tmp_path / "tampered.parquet"
    pq.write_table(_tamper(pq.read_table(codebook_file[0]), how), target)
    with pytest.raises(cb.CodebookError, match=r"tampered\.parquet"):
        cb.load(target)


def test_an_expected_hash_must_be_a_real_prefix(codebook_file: tuple[Path, str]) -> None:
    path, digest = codebook_file
    assert cb.load(path, digest[:12].upper()).content_hash == digest  # case does not matter
    for bad in ("", digest[:8]):  # an empty or short prefix would match anything
        with pytest.raises(cb.CodebookError, match="12 hex digits"):
            cb.load(path, bad)


def test_codebook_command_builds_and_evaluates(manifests: Path, tmp_path: Path) -> None:
    from tsfreq.cli import app

    target = tmp_path / "cb.parquet"
    built = CliRunner().invoke(app, ["codebook", "build", str(manifests), "--to", str(target), "--tokens", "64",
                                     "--json"])
    assert built.exit_code == 0, built.output
    summary = json.loads(built.stdout)
    assert summary["tokens"] == 64 and target.is_file()
    ev = CliRunner().invoke(app, ["codebook", "eval", str(target), str(manifests), "--json"])
    assert ev.exit_code == 0, ev.output
    rows = json.loads(ev.stdout)
    assert [r["dataset"] for r in rows] == ["pave"] and rows[0]["codebook_hash"] == summary["content_hash"]
    missing = CliRunner().invoke(app, ["codebook", "eval", str(tmp_path / "nope.parquet"), str(manifests)])
    assert missing.exit_code == 2
    other = manifests / "dataset=pave/model=e2edriver/split=train/hz=10"
    wrong = CliRunner().invoke(app, ["codebook", "build", str(other), "--to", str(tmp_path / "x.parquet")])
    assert wrong.exit_code == 2 and "autovla" in wrong.output and not (tmp_path / "x.parquet").exists()


def _fails_cleanly(args: list[str], *names: str) -> str:
    """Runs ``tsfreq ARGS``: exit 2, a message naming ``names``, no traceback."""
    from tsfreq.cli import app

    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit) and "Traceback" not in result.output
    flat = " ".join(result.output.split())
    assert all(n in flat for n in names), result.output
    return flat


def test_the_codebook_command_names_bad_input_and_exits_2(manifests: Path, codebook_file: tuple[Path, str],
                                                         tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    _fails_cleanly(["codebook", "build", str(manifests), "--to", str(tmp_path)], "is a folder")
    val = manifests / PAVE_VAL
    _fails_cleanly(["codebook", "build", str(val), "--to", str(tmp_path / "v.parquet")], "val partition", "train")
    _fails_cleanly(["codebook", "build", str(tmp_path / "nowhere"), "--to", str(tmp_path / "n.parquet")], "nowhere")
    _fails_cleanly(["codebook", "build", str(manifests), "--to", str(tmp_path / "t.parquet"), "--tokens", "1"],
                   "--tokens 1")
    _fails_cleanly(["codebook", "build", str(manifests), "--to", str(tmp_path / "t.parquet"), "--seed", "-1"],
                   "--seed -1")
    tampered = tmp_path / "tampered.parquet"
    pq.write_table(_tamper(pq.read_table(codebook_file[0]), "header not json"), tampered)
    _fails_cleanly(["codebook", "eval", str(tampered), str(manifests)], "tampered.parquet", "not JSON")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    _fails_cleanly(["codebook", "eval", str(tmp_path / "junk.parquet"), str(manifests)], "not a Parquet file")
    # an empty partition: build names it, eval reports it with null errors
    empty = tmp_path / "empty" / PAVE_TRAIN
    empty.mkdir(parents=True)
    pq.write_table(pq.read_table(manifests / PAVE_TRAIN / "manifest.parquet").slice(0, 0), empty / "manifest.parquet")
    sidecar = json.loads((manifests / PAVE_TRAIN / "_manifest.json").read_text())
    sidecar["files"]["manifest.parquet"] = file_sha256(empty / "manifest.parquet")  # a consistent empty partition
    (empty / "_manifest.json").write_text(json.dumps(sidecar))
    _fails_cleanly(["codebook", "build", str(tmp_path / "empty"), "--to", str(tmp_path / "e.parquet")],
                   "no futures", "0 rows")
    from tsfreq.cli import app

    ev = CliRunner().invoke(app, ["codebook", "eval", str(codebook_file[0]), str(empty), "--split", "train", "--json"])
    assert ev.exit_code == 0, ev.output
    row = json.loads(ev.stdout)[0]
    assert row["samples"] == 0 and row["ade_5s"] is None


# --------------------------------------------------------------------------- SFT data path and model


@pytest.fixture(scope="module")
def params(codebook_file: tuple[Path, str]) -> dict[str, Any]:
    from tsfreq.training.autovla import PRESETS

    return {**PRESETS["cpu"], "codebook": str(codebook_file[0]), "codebook_hash": codebook_file[1][:16]}


@pytest.fixture(scope="module")
def batch(manifests: Path, params: dict[str, Any]) -> dict[str, Any]:
    from tsfreq.training.autovla.model import collate_for
    from tsfreq.training.data.datasets import ManifestDataset

    ds = ManifestDataset(manifests / PAVE_TRAIN)
    return collate_for(params)(ds.__getitems__([0, 7]))


def test_video_patches_follow_the_processor_layout() -> None:
    from tsfreq.training.autovla.chat import video_patches

    frames = torch.randn(4, 3, 56, 84)
    pixels, grid = video_patches([frames])
    assert grid.tolist() == [[2, 4, 6]] and pixels.shape == (2 * 4 * 6, 3 * 2 * 14 * 14)
    # row 0: frames 0-1, the top-left patch, ordered (channel, time, y, x)
    np.testing.assert_array_equal(pixels[0].numpy(), frames[0:2, :, :14, :14].permute(1, 0, 2, 3).reshape(-1))
    # row 1: the patch right of it inside the same 2x2 merge block
    np.testing.assert_array_equal(pixels[1].numpy(), frames[0:2, :, :14, 14:28].permute(1, 0, 2, 3).reshape(-1))
    # row 2: the patch below the first (second row of the merge block)
    np.testing.assert_array_equal(pixels[2].numpy(), frames[0:2, :, 14:28, :14].permute(1, 0, 2, 3).reshape(-1))


@pytest.mark.skipif(not __import__("tsfreq.training.autovla.chat", fromlist=["x"]).torchvision_available(),
                    reason="transformers' video processor needs torchvision")
def test_video_patches_equal_the_transformers_video_processor() -> None:
    from transformers import Qwen2VLVideoProcessor

    from tsfreq.training.autovla.chat import video_patches

    frames = torch.randn(4, 3, 56, 84)
    ours, grid = video_patches([frames])
    theirs = Qwen2VLVideoProcessor(do_resize=False, do_rescale=False, do_normalize=False)(
        videos=[frames], return_tensors="pt", do_sample_frames=False)
    assert theirs["video_grid_thw"].tolist() == grid.tolist()
    torch.testing.assert_close(theirs["pixel_values_videos"], ours)


def test_the_labels_mask_everything_but_the_answer(batch: dict[str, Any], params: dict[str, Any]) -> None:
    from tsfreq.training.autovla.chat import IM_END, VIDEO_PAD
    from tsfreq.training.autovla.model import collate_for

    codec = collate_for(params).codec
    labels, ids, mask = batch["labels"], batch["input_ids"], batch["attention_mask"]
    assert "images" not in batch and batch["future"].shape == (2, 10, 3)
    for b in range(2):
        kept = torch.nonzero(labels[b] != -100).flatten()
        n = int(mask[b].sum())
        assert kept.tolist() == list(range(n - 11, n))  # 10 action tokens + <|im_end|>, nothing else
        answer = ids[b, kept]
        assert codec.token_index(answer[:10]).tolist() == batch["action_tokens"][b].tolist()
        assert int(answer[10]) == codec.tokenizer.convert_tokens_to_ids(IM_END)
        prompt = codec.tokenizer.decode(ids[b, : n - 11])
        assert prompt.count("<|vision_start|>") == 3 and "m/s" in prompt and prompt.endswith("assistant\n")
    video_tokens = int((ids == codec.tokenizer.convert_tokens_to_ids(VIDEO_PAD)).sum())
    assert video_tokens == int(batch["video_grid_thw"].prod(-1).sum()) // 4
    # the action tokens are the codebook's closed-loop encoding of the future
    book = cb.load(params["codebook"])
    assert batch["action_tokens"].tolist() == book.encode(batch["future"].numpy()).tolist()
    # the prompt for generation is the unmasked part, left-padded, its mask on the prompt alone
    for b in range(2):
        n = int(mask[b].sum()) - 11
        assert batch["prompt_input_ids"][b, -n:].tolist() == ids[b, :n].tolist()
        width = batch["prompt_attention_mask"].shape[1]
        assert batch["prompt_attention_mask"][b].tolist() == [0] * (width - n) + [1] * n
    assert mask[0].tolist() == [1] * int(mask[0].sum()) + [0] * (mask.shape[1] - int(mask[0].sum()))  # right-padded
    # 3 views per sample, each a 4-frame video: 2 temporal patches of 2 frames 0.5 s apart, 1 s per grid step
    assert batch["video_grid_thw"].shape == (6, 3) and (batch["video_grid_thw"][:, 0] == 2).all()
    assert batch["second_per_grid_ts"].tolist() == [1.0] * 6
    # the action tokens are special tokens: one id each, never split by the BPE
    tok = codec.tokenizer
    assert "<|act_0003|>" in tok.all_special_tokens
    assert tok("x<|act_0003|><|act_0255|>", add_special_tokens=False)["input_ids"][-2:] == \
        [int(codec.action_ids[3]), int(codec.action_ids[255])]


def test_one_optimisation_step_of_the_tiny_model_lowers_the_loss_on_a_real_batch(
        batch: dict[str, Any], params: dict[str, Any]) -> None:
    from tsfreq.training.harness import registry

    spec = registry.get("autovla")
    torch.manual_seed(0)
    model = spec.factory(**params)
    visual = model.vlm.model.visual
    assert not any(p.requires_grad for p in visual.parameters())  # vision tower frozen
    assert all(p.requires_grad for p in model.vlm.model.language_model.parameters())
    # as the harness does: every parameter handed to the optimizer, with weight decay
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    model.train()
    before = spec.loss(batch, model(batch))
    optimizer.zero_grad()
    before.backward()
    assert all(p.grad is None for p in visual.parameters())  # no gradient reaches the vision tower
    assert all(p.grad is not None for p in model.vlm.model.language_model.parameters())
    frozen = [p.clone() for p in visual.parameters()]
    optimizer.step()
    with torch.no_grad():
        after = spec.loss(batch, model(batch))
    assert float(after) < float(before.detach())
    assert all(torch.equal(a, b) for a, b in zip(frozen, visual.parameters(), strict=True))


def test_lora_trains_only_adapters_embeddings_and_head(batch: dict[str, Any], params: dict[str, Any]) -> None:
    pytest.importorskip("peft")
    from tsfreq.training.harness import registry

    spec = registry.get("autovla")
    torch.manual_seed(0)
    model = spec.factory(**{**params, "lora": {"r": 4, "alpha": 8}})
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n or "modules_to_save" in n for n in trainable)
    assert not any(".visual." in n for n in trainable)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    model.train()
    before = spec.loss(batch, model(batch))
    optimizer.zero_grad()
    before.backward()
    optimizer.step()
    assert float(spec.loss(batch, model(batch))) < float(before)


def test_local_weights_load_from_a_directory(batch: dict[str, Any], params: dict[str, Any], tmp_path: Path) -> None:
    from tsfreq.training.harness import registry

    spec = registry.get("autovla")
    torch.manual_seed(1)
    saved = spec.factory(**params)
    saved.vlm.save_pretrained(tmp_path)  # a local model directory as transformers writes it
    saved.codec.tokenizer.save_pretrained(tmp_path)
    # like Qwen2.5-VL-Instruct's, the folder's generation config asks for sampling and a repetition penalty
    config = json.loads((tmp_path / "generation_config.json").read_text())
    config.update(do_sample=True, temperature=0.1, top_k=1, repetition_penalty=50.0)
    (tmp_path / "generation_config.json").write_text(json.dumps(config))
    loaded = spec.factory(**{**params, "weights": str(tmp_path)})
    saved.eval()
    loaded.eval()
    with torch.no_grad():
        assert float(loaded.sft_loss(batch)) == pytest.approx(float(saved.sft_loss(batch)), rel=1e-6)
        # evaluation is plain greedy decoding whatever the folder asked for
        assert loaded.generate_tokens(batch, 10).tolist() == saved.generate_tokens(batch, 10).tolist()
    with pytest.raises(OptionError, match=r"no config\.json"):
        spec.factory(**{**params, "weights": str(tmp_path / "nothing")})
    # a folder whose tokenizer lacks the action tokens (a base model): their rows start at the text rows' mean
    from tsfreq.training.autovla.chat import local_tokenizer

    base = tmp_path / "base"
    saved.vlm.save_pretrained(base)
    local_tokenizer().save_pretrained(base)
    fresh = spec.factory(**{**params, "weights": str(base)})
    first = int(fresh.codec.action_ids[0])
    rows = fresh.vlm.get_input_embeddings().weight.detach()
    torch.testing.assert_close(rows[fresh.codec.action_ids], rows[:first].mean(0).expand(len(fresh.codec.action_ids), -1))
    # while a folder that has them (a fine-tuned model) keeps its trained rows
    ids = loaded.codec.action_ids
    assert torch.equal(loaded.vlm.get_input_embeddings().weight[ids], saved.vlm.get_input_embeddings().weight[ids])


def test_generation_decodes_to_ten_poses_and_flows_into_ade_fde(batch: dict[str, Any],
                                                                params: dict[str, Any]) -> None:
    from tsfreq.training.harness import registry
    from tsfreq.training.harness.metrics import DisplacementAccumulator

    model = registry.get("autovla").factory(**params)
    model.eval()
    with torch.no_grad():
        out = model(batch)
    assert out["trajectory"].shape == (2, 10, 3) and torch.isfinite(out["trajectory"]).all()
    assert out["counts"] == {"generated": 2, "malformed_generations": 0}  # constrained: always 10 tokens
    book = cb.load(params["codebook"])
    np.testing.assert_allclose(out["trajectory"].numpy(), book.decode(out["action_tokens"].numpy()), atol=1e-5)
    acc = DisplacementAccumulator(0.5, 10, (3.0, 5.0))
    acc.update(out["trajectory"], batch["future"], batch["future_mask"])
    result = acc.result()
    assert all(np.isfinite(result[k]) for k in ("ade_3s", "fde_3s", "ade_5s", "fde_5s"))
    # lambda_a adds the cross-entropy of the 10 action positions per sample (not the end token)
    with torch.no_grad():
        plain = float(model.sft_loss(batch))
        logits = model.vlm(**model._inputs(batch), use_cache=False).logits[:, :-1].float()
        target = batch["labels"][:, 1:]
        is_action = model.codec.token_index(target) >= 0
        assert int(is_action.sum()) == 20
        ce = float(torch.nn.functional.cross_entropy(logits[is_action], target[is_action]))
        model.action_loss_weight = 0.5
        assert float(model.sft_loss(batch)) == pytest.approx(plain + 0.5 * ce, rel=1e-5)


def test_a_malformed_generation_is_counted_and_scored_by_holding_the_last_pose(params: dict[str, Any]) -> None:
    from tsfreq.training.autovla.model import collate_for, decode_with_rule, parse_generation

    codec = collate_for(params).codec
    act = codec.action_ids
    eos, text = codec.eos_id, 5  # 5: an ordinary text token
    rows = torch.stack([
        torch.cat([act[[1] * 10], torch.tensor([eos])]),  # well formed
        torch.cat([act[[1] * 4], torch.tensor([eos] * 7)]),  # too short
        torch.cat([act[[1] * 3], torch.tensor([text]), act[[1] * 6], torch.tensor([eos])]),  # a text token
        torch.cat([act[[1] * 11]]),  # too long (no eos)
    ])
    tokens, malformed = parse_generation(codec, rows, 10)
    assert malformed.tolist() == [False, True, True, True]
    assert (tokens[1, :4] == 1).all() and (tokens[1, 4:] == -1).all()
    assert (tokens[2, :3] == 1).all() and (tokens[2, 3:] == -1).all()
    assert (tokens[3] == 1).all()
    book = codec.codebook
    poses = decode_with_rule(book, tokens)
    np.testing.assert_allclose(poses[1, 4:], np.repeat(poses[1, 3:4], 6, axis=0))  # held at the 4th pose
    np.testing.assert_allclose(poses[0], book.decode(tokens[:1])[0])
    none = decode_with_rule(book, np.full((1, 10), -1))
    np.testing.assert_array_equal(none, 0.0)


def test_the_constraint_allows_only_action_tokens_then_the_end_token(params: dict[str, Any]) -> None:
    from tsfreq.training.autovla.model import ActionConstraint, collate_for

    codec = collate_for(params).codec
    rule = ActionConstraint(prompt_width=7, steps=10, action_ids=codec.action_ids, eos_id=codec.eos_id)
    vocab = len(codec.tokenizer)
    scores = torch.randn(3, vocab, generator=torch.Generator().manual_seed(0))
    scores[:, 5] = 1e4  # a text token the model strongly prefers
    scores[:, codec.eos_id] = 1e4
    for made in range(11):
        picked = rule(torch.zeros(3, 7 + made, dtype=torch.long), scores.clone()).argmax(-1)
        if made < 10:
            assert (codec.token_index(picked) >= 0).all()
        else:
            assert (picked == codec.eos_id).all()


def test_unconstrained_generation_counts_and_scores_malformed_answers(batch: dict[str, Any],
                                                                      params: dict[str, Any]) -> None:
    from tsfreq.training.harness import registry

    torch.manual_seed(0)
    model = registry.get("autovla").factory(**{**params, "constrained": False})
    model.eval()
    with torch.no_grad():
        out = model(batch)
    # a random model over 768 tokens seldom writes 10 action tokens then the end token
    assert out["counts"] == {"generated": 2, "malformed_generations": 2}
    assert out["trajectory"].shape == (2, 10, 3) and torch.isfinite(out["trajectory"]).all()


def test_a_user_template_sets_the_prompt_and_the_instructions(manifests: Path, params: dict[str, Any],
                                                              tmp_path: Path) -> None:
    from tsfreq.training.autovla.chat import USER_TEXT
    from tsfreq.training.autovla.model import collate_for
    from tsfreq.training.data.datasets import ManifestDataset

    ds = ManifestDataset(manifests / PAVE_TRAIN)
    samples = ds.__getitems__([0])
    template = tmp_path / "prompt.toml"
    template.write_text('system = "Drive {steps} steps."\n[instructions]\n'
                        'unknown = "UNKNOWN-CMD"\nstraight = "STRAIGHT-CMD"\nleft = "LEFT-CMD"\nright = "RIGHT-CMD"\n')
    collator = collate_for({**params, "template": str(template)})
    assert collator.codec.template["user"] == USER_TEXT  # the default user turn asks for action tokens
    out = collator(samples)
    text = collator.codec.tokenizer.decode(out["input_ids"][0])
    assert "Drive 10 steps." in text and "action tokens" in text
    assert sum(f"{c}-CMD" in text for c in ("UNKNOWN", "STRAIGHT", "LEFT", "RIGHT")) == 1


def test_uint8_batches_give_the_same_video_patches_as_float32_ones(manifests: Path, params: dict[str, Any]) -> None:
    from tsfreq.training.autovla.model import collate_for
    from tsfreq.training.data.datasets import ManifestDataset

    collate = collate_for(params)
    if collate.codec.video_backend != "tsfreq":
        pytest.skip("the processor normalises uint8 frames itself")
    as_float = collate(ManifestDataset(manifests / PAVE_TRAIN).__getitems__([3]))
    as_uint8 = collate(ManifestDataset(manifests / PAVE_TRAIN, image_dtype="uint8").__getitems__([3]))
    torch.testing.assert_close(as_uint8["pixel_values_videos"], as_float["pixel_values_videos"], atol=1e-4, rtol=0)
    assert torch.equal(as_uint8["input_ids"], as_float["input_ids"])


def test_the_collator_refuses_anything_but_3_views_of_4_frames(manifests: Path, params: dict[str, Any]) -> None:
    from tsfreq.errors import InputError
    from tsfreq.training.autovla.model import collate_for
    from tsfreq.training.data.datasets import ManifestDataset

    sample = dict(ManifestDataset(manifests / PAVE_TRAIN)[0])
    sample["images"], sample["images_hw"] = sample["images"][:, 1:], sample["images_hw"][:, 1:]  # t-1.0 ... t
    with pytest.raises(InputError, match="3 views x 4 frames"):
        collate_for(params)([sample])


def test_the_factory_requires_the_codebook_and_its_hash(codebook_file: tuple[Path, str]) -> None:
    from tsfreq.training.harness import registry

    spec = registry.get("autovla")
    with pytest.raises(OptionError, match="codebook_hash"):
        spec.factory(size="tiny", codebook=str(codebook_file[0]))
    with pytest.raises(cb.CodebookError, match="not the expected"):
        spec.factory(size="tiny", codebook=str(codebook_file[0]), codebook_hash="0" * 16)
    with torch.device("meta"):  # tsfreq models: counts without weights or a codebook
        study = spec.factory(**spec.presets["study"])
    assert 3.5e9 < sum(p.numel() for p in study.parameters()) < 4.0e9


# --------------------------------------------------------------------------- the sweep


def test_a_sweep_runs_autovla_cpu_beside_e2edriver_and_the_report_shows_it(
        manifests: Path, codebook_file: tuple[Path, str], tmp_path: Path) -> None:
    from tsfreq.cli import app
    from tsfreq.training.harness import parse_config, read_results, run_sweep

    data = {
        "results": "results.parquet", "device": "cpu", "threads": 1, "hz": [2, 10], "seeds": [0],
        "dataset": [{"name": "pave", "root": "bundled", "manifests": str(manifests), "val_hz": 10}],
        "model": [
            {"name": "autovla", "preset": "cpu",
             "params": {"codebook": str(codebook_file[0]), "codebook_hash": codebook_file[1][:16]}},
            {"name": "e2edriver", "preset": "cpu"},
        ],
        "protocol": {"optimizer": "adamw", "lr": 1e-3, "batch_size": 2, "steps": 2, "eval_batch_size": 16},
    }
    summary = run_sweep(parse_config(data, tmp_path), show_progress=False)
    assert len(summary.ran) == 4
    rows = read_results(tmp_path / "results.parquet")
    vla = [r for r in rows if r["model_name"] == "autovla"]
    assert sorted(r["hz"] for r in vla) == [2.0, 10.0]
    for r in vla:
        assert r["contract"] == "autovla" and r["val_samples"] == 45
        assert all(np.isfinite(r[k]) for k in ("ade_3s", "fde_3s", "ade_5s", "fde_5s"))
        assert codebook_file[1][:16] in r["config"]  # the codebook's hash is recorded in every run
        counts = json.loads(r["eval_counts"])
        assert counts == {"generated": 45, "malformed_generations": 0}
    report = CliRunner().invoke(app, ["report", str(tmp_path / "results.parquet"), "--to", str(tmp_path / "rep")])
    assert report.exit_code == 0, report.output
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "autovla@cpu" in text and "e2edriver@cpu" in text
