"""tsfreq.training: frames, samples per contract, datasets, sharding, cache and error policy."""

from __future__ import annotations

import json
import math
import pickle
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lanes import examples

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader  # noqa: E402

from tsfreq.errors import InputError  # noqa: E402
from tsfreq.manifests.builder import BuildOptions, build_manifests  # noqa: E402
from tsfreq.manifests.contracts import load_contracts  # noqa: E402
from tsfreq.schema import COMMANDS, MANIFEST  # noqa: E402
from tsfreq.training.data.anchors import AnchorTable, CameraRef, open_partition  # noqa: E402
from tsfreq.training.data.cache import FrameCache  # noqa: E402
from tsfreq.training.data.datasets import IterableManifestDataset, ManifestDataset, collate  # noqa: E402
from tsfreq.training.data.frames import (  # noqa: E402
    CameraGeometry,
    FrameLoader,
    FrameReadError,
    ImageSpec,
    JpegDecoder,
    jpeg_size,
    normalize_images,
)
from tsfreq.training.data.samples import IMAGE_SPECS  # noqa: E402
from tsfreq.training.data.sharding import (  # noqa: E402
    ShardedSampler,
    epoch_order,
    shard_range,
    shuffle_buffer,
    worker_owns_batch,
)

try:
    import simplejpeg  # noqa: F401

    DECODERS: tuple[str, ...] = ("simplejpeg", "opencv")
except ImportError:  # the OpenCV fallback alone
    DECODERS = ("opencv",)

# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def pave_out(pave_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Manifests of the bundled PAVE sample (``pave_root``) at 2 and 10 Hz, all four contracts."""
    out = tmp_path_factory.mktemp("pave-manifests")
    build_manifests(BuildOptions(dataset="pave", hz=[2.0, 10.0], out=out, root=pave_root))
    return out


def part(out: Path, model: str, hz: str = "10", split: str = "train") -> Path:
    return out / f"dataset=pave/model={model}/split={split}/hz={hz}"


def reference_decode(path: Path, reduction: int) -> np.ndarray:
    """An independent decode: OpenCV at 1/reduction, RGB."""
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}[reduction]
    bgr = cv2.imread(str(path), flag)
    assert bgr is not None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def jpeg(width: int, height: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    image = np.stack([(x * 255 // width), (y * 255 // height), np.full_like(x, rng.integers(256))], -1)
    ok, data = cv2.imencode(".jpg", image.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return bytes(data.tobytes())


def _trajectory(offsets: list[float]) -> list[dict[str, float]]:
    return [{"dt_s": o, "x": 2.0 * o, "y": 0.1 * o, "heading": 0.01 * o, "vx": 2.0, "vy": 0.0, "ax": 0.5,
             "ay": 0.0} for o in offsets]


def write_synthetic(folder: Path, root: Path, anchors: int, byte_ranges: bool, size: tuple[int, int] = (96, 64),
                    model: str = "e2edriver") -> list[list[bytes]]:
    """A partition whose anchors each show two cameras with their own JPEG.

    With ``byte_ranges`` the JPEGs sit at known offsets inside one shard file with
    filler between them (the Waymo layout); else each is a file. Returns the JPEG bytes
    per anchor and camera.
    """
    contract = load_contracts()[model]
    blobs = [[jpeg(*size, seed=10 * a + c) for c in range(2)] for a in range(anchors)]
    root.mkdir(parents=True, exist_ok=True)
    shard = bytearray(b"\x00" * 37)
    rows = []
    for a in range(anchors):
        t_us = 1_000_000 + a * 100_000
        cameras = []
        for c, (name, role) in enumerate((("FRONT", "front"), ("FRONT_LEFT", "front_left"))):
            data = blobs[a][c]
            rng: tuple[int | None, int | None]
            if byte_ranges:
                offset = len(shard)
                shard += data + b"\x07" * (11 + a)
                uri, rng = "segment-0.tfrecord", (offset, len(data))
            else:
                uri, rng = f"images/{a:03d}_{name}.jpg", (None, None)
                (root / uri).parent.mkdir(parents=True, exist_ok=True)
                (root / uri).write_bytes(data)
            cameras.append({"name": name, "role": role, "uri": uri, "t_us": t_us, "width": size[0],
                            "height": size[1], "byte_offset": rng[0], "byte_length": rng[1]})
        rows.append({
            "sample_id": f"synth/s0/{t_us}", "dataset": "synth", "split": "train", "scene_id": "s0", "model": model,
            "hz": 10.0, "replica": 0, "phase_s": 0.0, "grid_t_us": t_us, "snap_error_us": 0, "frame": a,
            "t_us": t_us, "source_id": str(a),
            "context_frames": [{"offset_s": 0.0, "frame": a, "t_us": t_us, "cameras": cameras}],
            "recon_frame": None,
            "calibrations": [{"name": c["name"], "role": c["role"], "width": size[0], "height": size[1],
                              "intrinsic": [50.0, 0, 48.0, 0, 50.0, 32.0, 0, 0, 1], "distortion": [],
                              "extrinsic": [float(v) for v in np.eye(4).ravel()]} for c in cameras],
            "history": _trajectory(contract.history_offsets_s()), "future": _trajectory(contract.future_offsets_s()),
            "command": COMMANDS[a % 4], "command_source": "synthetic", "speed": 2.0, "vx": 2.0, "vy": 0.0,
            "ax": 0.5, "ay": 0.0, "x": None, "y": None, "yaw": None,
        })
    if byte_ranges:
        (root / "segment-0.tfrecord").write_bytes(bytes(shard))
    folder.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST), folder / "manifest.parquet")
    (folder / "_manifest.json").write_text(json.dumps({"contract": contract.as_record(),
                                                      "partition": {"model": model, "dataset": "synth"}}))
    return blobs


def sample(ds: ManifestDataset, i: int) -> dict[str, Any]:
    out = ds[i]
    assert out is not None
    return out


def rows_of(partition: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = pq.read_table(partition / "manifest.parquet").to_pylist()
    return rows


# --------------------------------------------------------------------------- samples per contract


def test_e2edriver_sample_matches_its_manifest_row(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "e2edriver")
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    dsf = ManifestDataset(p, pave_root)
    rows = rows_of(p)
    for i in (0, 7, len(ds) - 1):
        row, s, f = rows[i], sample(ds, i), sample(dsf, i)
        cams = row["context_frames"][0]["cameras"]
        v = len(cams)
        assert s["sample_id"] == row["sample_id"] and s["index"] == i
        assert s["images"].shape == (v, 3, 12, 16) and s["images"].dtype == torch.uint8  # 64x48 / 4
        assert f["images"].shape == (v, 3, 12, 16) and f["images"].dtype == torch.float32
        for c, cam in enumerate(cams):  # DCT-domain 1/4 decode of exactly the manifest's file
            expect = reference_decode(pave_root / cam["uri"], 4)
            assert np.abs(s["images"][c].permute(1, 2, 0).numpy().astype(int) - expect).max() <= 2
        assert torch.equal(normalize_images(s["images"], ds.spec.mean, ds.spec.std), f["images"])
        hist = np.array([[p[k] for k in ("x", "y", "vx", "vy", "ax", "ay")] for p in row["history"]])
        assert s["history"].shape == (16, 6) and s["history"].dtype == torch.float32
        np.testing.assert_allclose(s["history"].numpy(), hist, rtol=1e-6, atol=1e-5)
        assert s["future"].shape == (20, 2)
        np.testing.assert_allclose(s["future"].numpy(), [[p["x"], p["y"]] for p in row["future"]], atol=1e-5)
        assert s["command"].tolist() == [1.0 if c == row["command"] else 0.0 for c in COMMANDS]
        assert s["history_mask"].all() and s["future_mask"].all() and s["camera_mask"].shape == (v,)
        assert s["images_hw"].tolist() == [[12, 16]] * v


def test_bev_e2edriver_intrinsics_follow_the_resize_and_extrinsics_are_copied(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "bev-e2edriver")
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    row, s = rows_of(p)[3], sample(ds, 3)
    v = len(row["context_frames"][0]["cameras"])
    assert s["intrinsics"].shape == (v, 3, 3) and s["extrinsics"].shape == (v, 4, 4)
    for c, cam in enumerate(row["context_frames"][0]["cameras"]):
        cal = next(k for k in row["calibrations"] if k["role"] == cam["role"])
        k = np.array(cal["intrinsic"]).reshape(3, 3)
        sx, sy = 16 / cal["width"], 12 / cal["height"]
        expect = [[k[0, 0] * sx, 0, (k[0, 2] + 0.5) * sx - 0.5], [0, k[1, 1] * sy, (k[1, 2] + 0.5) * sy - 0.5],
                  [0, 0, 1]]
        np.testing.assert_allclose(s["intrinsics"][c].numpy(), expect, rtol=1e-5)
        np.testing.assert_allclose(s["extrinsics"][c].numpy().ravel(), cal["extrinsic"], rtol=1e-6)


def test_adjusted_intrinsics_project_a_point_where_the_resized_image_shows_it(tmp_path: Path) -> None:
    """A bright blob at a projected point lands where the adjusted K projects it, after crop + 1/4 resize."""
    w, h = 640, 480
    k = np.array([[400.0, 0, 319.5], [0, 400.0, 239.5], [0, 0, 1]])
    point = np.array([1.2, -0.7, 5.0])
    u, v, _ = k @ point / point[2]
    image = np.zeros((h, w, 3), np.uint8)
    cv2.circle(image, (round(u), round(v)), 10, (255, 255, 255), -1)
    (tmp_path / "cam.jpg").write_bytes(cv2.imencode(".jpg", image)[1].tobytes())
    camera = CameraRef("CAM", "front", "cam.jpg", 0, w, h, None, None)
    for spec in (ImageSpec(scale=0.25), ImageSpec(scale=0.3, crop=(64, 32, 512, 384)), ImageSpec(scale=0.5)):
        geometry = spec.geometry(w, h)
        out = FrameLoader(tmp_path).load(camera, geometry)
        k2 = geometry.adjust_intrinsics(k)
        u2, v2, _ = k2 @ point / point[2]
        gray = out.astype(float).sum(-1)
        ys, xs = np.nonzero(gray > gray.max() * 0.5)
        assert abs(xs.mean() - u2) < 0.6 and abs(ys.mean() - v2) < 0.6, spec


def test_tiny_ssr_sample_has_both_context_frames_and_the_reconstruction_frame(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "tiny-ssr")
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    row, s = rows_of(p)[5], sample(ds, 5)
    frames = sorted(row["context_frames"], key=lambda f: f["offset_s"])
    v = len(frames[-1]["cameras"])
    assert [f["offset_s"] for f in frames] == [-0.5, 0.0]
    assert s["images"].shape == (2, v, 3, 32, 32)  # 64x48 * 0.4 = 26x20, padded to 32
    assert s["recon_images"].shape == (v, 3, 32, 32)
    assert s["images_hw"][0, 0].tolist() == [20, 26]
    assert s["images"][:, :, :, 20:].sum() == 0 and s["images"][:, :, :, :, 26:].sum() == 0
    resize = ImageSpec(scale=0.4, interpolation="bilinear").geometry(64, 48)
    loader = FrameLoader(pave_root, "opencv")
    for t, frame in enumerate(frames):
        for c, cam in enumerate(frame["cameras"]):
            ref = loader.load(CameraRef(**cam), resize)  # the other decoder, no cache
            assert np.abs(s["images"][t, c, :, :20, :26].permute(1, 2, 0).numpy().astype(int) - ref).max() <= 3
    recon_uris = [c["uri"] for c in row["recon_frame"]["cameras"]]
    assert row["recon_frame"]["offset_s"] == 0.5 and len(recon_uris) == v
    vx, vy, ax, ay = (row[k] for k in ("vx", "vy", "ax", "ay"))
    rate = (vx * ay - vy * ax) / (vx * vx + vy * vy)  # every sample anchor moves faster than 0.5 m/s
    assert s["ego_state"].tolist() == pytest.approx([row[k] for k in ("speed", "vx", "vy", "ax", "ay")] + [rate],
                                                    rel=1e-6, abs=1e-6)
    assert s["future"].shape == (6, 2) and s["intrinsics"].shape == (v, 3, 3) and s["extrinsics"].shape == (v, 4, 4)
    np.testing.assert_allclose(s["future"].numpy(), [[q["x"], q["y"]] for q in row["future"]], atol=1e-5)


def test_autovla_sample_is_three_views_by_four_frames_ending_at_t(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "autovla", hz="2")
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    row, s = rows_of(p)[2], sample(ds, 2)
    frames = sorted(row["context_frames"], key=lambda f: f["offset_s"])
    assert [f["offset_s"] for f in frames] == [-1.5, -1.0, -0.5, 0.0]
    assert s["images"].shape[:3] == (3, 4, 3)
    h, w = s["images"].shape[-2:]
    assert h % 28 == 0 and w % 28 == 0 and abs(h * w / (28 * 28 * 128) - 1) < 0.2
    loader = FrameLoader(pave_root)
    geometry = IMAGE_SPECS["autovla"].geometry(64, 48)
    for view in range(3):
        assert frames[0]["cameras"][view]["role"] == ("front", "front_left", "front_right")[view]
        for f in range(4):
            ref = loader.load(CameraRef(**frames[f]["cameras"][view]), geometry)
            assert torch.equal(s["images"][view, f].permute(1, 2, 0), torch.from_numpy(ref))
    assert s["speed"].shape == () and s["speed"].item() == pytest.approx(row["speed"])
    assert s["acceleration"].item() == pytest.approx(row["ax"])
    assert isinstance(s["instruction"], str) and s["instruction"]
    assert s["future"].shape == (10, 3)
    np.testing.assert_allclose(s["future"].numpy(), [[q["x"], q["y"], q["heading"]] for q in row["future"]],
                               atol=1e-5)


def test_a_partition_built_from_the_bundled_sample_finds_its_root(pave_root: Path, tmp_path: Path) -> None:
    build_manifests(BuildOptions(dataset="pave", hz=[2.0], out=tmp_path, models=["e2edriver"]))
    ds = ManifestDataset(part(tmp_path, "e2edriver", hz="2"))
    assert ds.root == pave_root and sample(ds, 0)["images"].shape[0] == 4
    moved = tmp_path / "moved"
    shutil.copytree(part(tmp_path, "e2edriver", hz="2"), moved)  # no build.json beside it any more
    with pytest.raises(InputError, match="pass the dataset root"):
        ManifestDataset(moved)
    with pytest.raises(InputError, match=r"no manifest\.parquet"):
        ManifestDataset(tmp_path / "nowhere")


def test_byte_range_frames_decode_the_exact_jpeg_bytes(tmp_path: Path) -> None:
    blobs = write_synthetic(tmp_path / "p", tmp_path / "root", 4, byte_ranges=True)
    ds = ManifestDataset(tmp_path / "p", tmp_path / "root", spec=ImageSpec(scale=1.0), image_dtype="uint8")
    for a in range(4):
        s = sample(ds, a)
        for c in range(2):
            expect = JpegDecoder("opencv").decode(blobs[a][c])
            assert np.abs(s["images"][c].permute(1, 2, 0).numpy().astype(int) - expect).max() <= 2
    assert ds.stats()["bytes_read"] == sum(len(b) for row in blobs for b in row)


def test_decoders_agree_and_reduce_in_the_dct_domain(tmp_path: Path) -> None:
    data = jpeg(320, 200, 3)
    assert jpeg_size(data) == (320, 200)
    for backend in DECODERS:
        dec = JpegDecoder(backend)
        assert dec.size(data) == (320, 200)
        for d in (1, 2, 4, 8):
            assert dec.decode(data, d).shape == (math.ceil(200 / d), math.ceil(320 / d), 3)
    a, b = (JpegDecoder(d).decode(data, 4) for d in ("auto", "opencv"))
    assert np.abs(a.astype(int) - b).max() <= 3


@settings(max_examples=examples(200), deadline=None)
@given(st.integers(16, 4000), st.integers(16, 3000), st.floats(0.05, 1.0))
def test_reduction_is_the_largest_that_still_covers_the_target(w: int, h: int, scale: float) -> None:
    g = ImageSpec(scale=scale).geometry(w, h)
    d = g.reduction
    assert math.ceil(w / d) >= g.size[0] and math.ceil(h / d) >= g.size[1]
    if d < 8:
        assert math.ceil(w / (2 * d)) < g.size[0] or math.ceil(h / (2 * d)) < g.size[1]


def test_contract_reduced_size_needs_no_resize_for_waymo_cameras() -> None:
    for w, h in ((1920, 1280), (1920, 886)):
        g = IMAGE_SPECS["e2edriver"].geometry(w, h)
        assert g.reduction == 4 and g.size == (math.ceil(w / 4), math.ceil(h / 4))
    assert isinstance(IMAGE_SPECS["e2edriver"].geometry(1920, 886), CameraGeometry)


# --------------------------------------------------------------------------- sharding and order


def _ids(loader: DataLoader) -> list[str]:
    return [sid for batch in loader for sid in batch["sample_id"]]


def test_every_anchor_once_per_epoch_across_two_ranks_and_two_workers(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "e2edriver")
    n = open_partition(p).num_rows
    everyone = {r["sample_id"] for r in rows_of(p)}
    seen_map, seen_stream = [], []
    for rank in range(2):
        ds = ManifestDataset(p, pave_root, image_dtype="uint8")
        sampler = ds.sampler(rank=rank, world_size=2, seed=3)
        sampler.set_epoch(1)
        seen_map += _ids(DataLoader(ds, batch_size=8, sampler=sampler, num_workers=2, collate_fn=collate))
        it = IterableManifestDataset(p, pave_root, rank=rank, world_size=2, batch_size=8, seed=3, image_dtype="uint8")
        it.set_epoch(1)
        seen_stream += _ids(DataLoader(it, batch_size=8, num_workers=2, collate_fn=collate))
    for seen in (seen_map, seen_stream):
        assert len(seen) == n and set(seen) == everyone


def test_stream_order_is_the_same_for_any_number_of_workers(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "e2edriver", hz="2")
    it = IterableManifestDataset(p, pave_root, batch_size=4, seed=5, image_dtype="uint8", shuffle_buffer=16)
    it.set_epoch(2)
    alone = _ids(DataLoader(it, batch_size=4, num_workers=0, collate_fn=collate))
    two = _ids(DataLoader(it, batch_size=4, num_workers=2, collate_fn=collate))
    assert alone == two


def test_same_seed_and_epoch_give_the_same_order_and_another_epoch_another(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "e2edriver")
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    a, b = ds.sampler(seed=7), ds.sampler(seed=7)
    a.set_epoch(4)
    b.set_epoch(4)
    assert list(a) == list(b)
    b.set_epoch(5)
    assert list(a) != list(b)
    s1 = IterableManifestDataset(p, pave_root, seed=7, shuffle_buffer=32)
    s2 = IterableManifestDataset(p, pave_root, seed=7, shuffle_buffer=32)
    order = [[t.anchor(i).sample_id for t, i in s.stream()] for s in (s1, s2)]
    assert order[0] == order[1] and order[0] != [r["sample_id"] for r in rows_of(p)]
    s2.set_epoch(1)
    assert [t.anchor(i).sample_id for t, i in s2.stream()] != order[0]


def test_resume_at_a_step_gives_the_rest_of_the_epoch(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "e2edriver")
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    sampler = ds.sampler(rank=1, world_size=2, seed=11)
    sampler.set_epoch(3)
    full = _ids(DataLoader(ds, batch_size=4, sampler=sampler, collate_fn=collate))
    sampler.set_epoch(3, start_step=5, batch_size=4)
    assert _ids(DataLoader(ds, batch_size=4, sampler=sampler, collate_fn=collate)) == full[20:]
    it = IterableManifestDataset(p, pave_root, rank=1, world_size=2, batch_size=4, seed=11, image_dtype="uint8")
    it.set_epoch(3)
    stream = _ids(DataLoader(it, batch_size=4, collate_fn=collate))
    it.set_epoch(3, start_step=5)
    assert _ids(DataLoader(it, batch_size=4, num_workers=2, collate_fn=collate)) == stream[20:]


@settings(max_examples=examples(100), deadline=None)
@given(st.integers(0, 500), st.integers(1, 8), st.integers(1, 4), st.integers(0, 10**6), st.integers(0, 50))
def test_shards_partition_the_epoch_order(n: int, ranks: int, workers: int, seed: int, epoch: int) -> None:
    order = epoch_order(n, seed, epoch)
    assert sorted(order.tolist()) == list(range(n))
    assert np.array_equal(order, epoch_order(n, seed, epoch))
    parts = [order[slice(*shard_range(n, ranks, r))] for r in range(ranks)]
    assert sorted(np.concatenate(parts).tolist()) == list(range(n))
    assert max(len(q) for q in parts) - min(len(q) for q in parts) <= 1
    for batch in range(20):
        assert sum(worker_owns_batch(batch, 3, w, workers) for w in range(workers)) == (batch >= 3)


@settings(max_examples=examples(100), deadline=None)
@given(st.lists(st.integers(), max_size=300), st.integers(0, 64), st.integers(0, 1000))
def test_shuffle_buffer_is_a_deterministic_permutation(items: list[int], size: int, seed: int) -> None:
    out = list(shuffle_buffer(items, size, np.random.default_rng(seed)))
    assert sorted(out) == sorted(items)
    assert out == list(shuffle_buffer(items, size, np.random.default_rng(seed)))


def test_sampler_len_and_explicit_rank() -> None:
    s = ShardedSampler(10, rank=2, world_size=3, shuffle=False)
    assert list(s) == [6, 7, 8, 9] and len(s) == 4
    with pytest.raises(ValueError):
        ShardedSampler(10, rank=3, world_size=3)


# --------------------------------------------------------------------------- errors and drops


def test_a_missing_image_is_an_error_naming_the_uri_and_the_sample(tmp_path: Path) -> None:
    write_synthetic(tmp_path / "p", tmp_path / "root", 3, byte_ranges=False)
    (tmp_path / "root" / "images" / "001_FRONT_LEFT.jpg").unlink()
    ds = ManifestDataset(tmp_path / "p", tmp_path / "root")
    with pytest.raises(FrameReadError, match=r"images/001_FRONT_LEFT\.jpg: file not found .*synth/s0/1100000"):
        sample(ds, 1)


def test_corrupt_or_truncated_images_are_errors(tmp_path: Path) -> None:
    write_synthetic(tmp_path / "p", tmp_path / "root", 3, byte_ranges=False)
    (tmp_path / "root" / "images" / "000_FRONT.jpg").write_bytes(b"this is not a jpeg")
    data = (tmp_path / "root" / "images" / "002_FRONT.jpg").read_bytes()
    (tmp_path / "root" / "images" / "002_FRONT.jpg").write_bytes(data[: len(data) // 2])
    for decoder in DECODERS:
        ds = ManifestDataset(tmp_path / "p", tmp_path / "root", decoder=decoder)
        with pytest.raises(FrameReadError, match=r"000_FRONT\.jpg: not a JPEG .*synth/s0/1000000"):
            sample(ds, 0)
        with pytest.raises(FrameReadError, match=r"002_FRONT\.jpg: .*(JPEG|truncated).*synth/s0/1200000"):
            sample(ds, 2)


def test_a_byte_range_past_the_shard_end_is_an_error(tmp_path: Path) -> None:
    write_synthetic(tmp_path / "p", tmp_path / "root", 2, byte_ranges=True)
    shard = tmp_path / "root" / "segment-0.tfrecord"
    shard.write_bytes(shard.read_bytes()[:-200])
    ds = ManifestDataset(tmp_path / "p", tmp_path / "root")
    with pytest.raises(FrameReadError, match=r"segment-0\.tfrecord \[bytes \d+\+\d+\]: short read: .*synth/s0/1100000"):
        sample(ds, 1)


def test_drop_policy_counts_reports_and_leaves_the_sample_out(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    write_synthetic(tmp_path / "p", tmp_path / "root", 6, byte_ranges=False)
    (tmp_path / "root" / "images" / "002_FRONT.jpg").unlink()
    (tmp_path / "root" / "images" / "004_FRONT_LEFT.jpg").write_bytes(b"\xff\xd8garbage")
    ds = ManifestDataset(tmp_path / "p", tmp_path / "root", on_error="drop", image_dtype="uint8")
    with caplog.at_level("WARNING", logger="tsfreq.training"):
        batches = list(DataLoader(ds, batch_size=3, collate_fn=collate))
    assert [b["dropped"] for b in batches] == [1, 1]
    assert [sid for b in batches for sid in b["sample_id"]] == [f"synth/s0/{1_000_000 + a * 100_000}"
                                                                 for a in (0, 1, 3, 5)]
    assert batches[0]["images"].shape[0] == 2
    stats = ds.stats()
    assert stats["dropped"] == 2 and any("002_FRONT.jpg" in m for m in stats["drop_log"])
    assert "synth/s0/1200000" in caplog.text and "004_FRONT_LEFT.jpg" in caplog.text
    it = IterableManifestDataset(tmp_path / "p", tmp_path / "root", on_error="drop", batch_size=3)
    assert sum(b["dropped"] for b in DataLoader(it, batch_size=3, num_workers=2, collate_fn=collate)) == 2


# --------------------------------------------------------------------------- cache and buffers


def test_frame_cache_serves_frames_shared_by_neighbouring_anchors(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "tiny-ssr")
    table = AnchorTable(open_partition(p).read())
    refs = [(c.uri, c.byte_offset) for i in range(len(table)) for f in
            (*table.anchor(i).context_frames, table.anchor(i).recon_frame) if f is not None for c in f.cameras]
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    hits = sum(s["cache_hits"] for s in (sample(ds, i) for i in range(len(ds))))
    assert hits == len(refs) - len(set(refs)) > 0  # every repeat of a frame is a hit
    assert ds.stats()["cache"]["hit_rate"] == pytest.approx(hits / len(refs))
    off = ManifestDataset(p, pave_root, image_dtype="uint8", cache_bytes=0)
    assert sum(sample(off, i)["cache_hits"] for i in range(len(off))) == 0
    assert torch.equal(sample(off, 9)["images"], sample(ds, 9)["images"])  # a cached frame equals a fresh decode
    assert ManifestDataset(part(pave_out, "e2edriver"), pave_root).loader.cache is None  # single-frame: no cache


def test_frame_cache_is_lru_by_bytes_and_empty_in_each_new_process() -> None:
    cache = FrameCache(max_bytes=300)
    for k in "abc":
        cache.put(k, np.zeros(100, np.uint8))
    assert cache.get("a") is not None  # a is now the most recent
    cache.put("d", np.zeros(100, np.uint8))
    assert cache.get("b") is None and cache.get("a") is not None and cache.evictions == 1
    assert cache.stats()["hit_rate"] == pytest.approx(2 / 3)
    clone = pickle.loads(pickle.dumps(cache))
    assert len(clone) == 0 and clone.max_bytes == 300 and clone.hits == 0


def test_batches_are_the_decode_buffer_itself_and_recycled_only_once_released(pave_out: Path, pave_root: Path) -> None:
    p = part(pave_out, "e2edriver", hz="2")
    ds = ManifestDataset(p, pave_root, image_dtype="uint8")
    samples = [s for s in ds.__getitems__([0, 1, 2]) if s is not None]
    batch = collate(list(samples))
    assert batch["images"].untyped_storage().data_ptr() == samples[0]["images"].untyped_storage().data_ptr()
    assert batch["images"].shape[0] == 3 and torch.equal(batch["images"][1], samples[1]["images"])
    fresh = [b["images"].clone() for b in DataLoader(ds, batch_size=2, num_workers=1, collate_fn=collate)]
    recycled = ManifestDataset(p, pave_root, image_dtype="uint8", reuse_buffers=4)
    kept = []
    for b in DataLoader(recycled, batch_size=2, num_workers=1, collate_fn=collate, prefetch_factor=2):
        kept.append(b["images"].clone())
    assert len(kept) == len(fresh) and all(torch.equal(x, y) for x, y in zip(kept, fresh, strict=True))
    two = ManifestDataset(p, pave_root, image_dtype="uint8", reuse_buffers=2)
    dropped = [collate(two.__getitems__([i, i + 1]))["images"].untyped_storage().data_ptr() for i in (0, 2, 4)]
    assert dropped[0] == dropped[1] == dropped[2]  # each batch released before the next: one buffer serves all
    held = [collate(two.__getitems__([i, i + 1]))["images"] for i in (0, 2, 4)]
    assert len({h.untyped_storage().data_ptr() for h in held}) == 3  # held batches: never shared
    assert all(torch.equal(h, k) for h, k in zip(held, kept, strict=False))


# --------------------------------------------------------------------------- whole batches


def _assert_same_batch(fast: dict[str, Any], slow: dict[str, Any]) -> None:
    assert list(fast) == list(slow)
    for key, value in fast.items():
        other = slow[key]
        if isinstance(value, torch.Tensor):
            assert value.dtype == other.dtype and value.shape == other.shape, key
            assert torch.equal(value, other), key
        else:
            assert value == other, key


@pytest.mark.parametrize("model", ["e2edriver", "bev-e2edriver", "tiny-ssr", "autovla"])
def test_a_whole_batch_collates_exactly_like_its_samples(pave_out: Path, pave_root: Path, model: str) -> None:
    ds = ManifestDataset(part(pave_out, model), pave_root, image_dtype="uint8", cache_bytes=0)
    batch = ds.__getitems__([3, 0, 2])
    samples = list(batch)
    assert len(samples) == 3 and all(s is not None for s in samples)
    _assert_same_batch(collate(batch), collate(samples))
    single = ds[2]
    assert single is not None and isinstance(single["index"], int) and single["sample_id"] == samples[2]["sample_id"]
    assert torch.equal(single["images"], samples[2]["images"]) and batch[-1]["index"] == samples[2]["index"]
    with pytest.raises(IndexError):
        batch[3]


def test_a_whole_batch_with_drops_collates_like_its_samples(tmp_path: Path) -> None:
    write_synthetic(tmp_path / "p", tmp_path / "root", 4, byte_ranges=False)
    (tmp_path / "root" / "images" / "001_FRONT.jpg").unlink()
    ds = ManifestDataset(tmp_path / "p", tmp_path / "root", on_error="drop")
    batch = ds.__getitems__([0, 1, 2, 3])
    assert batch[1] is None and batch.kept.tolist() == [True, False, True, True]
    fast = collate(batch)
    assert fast["dropped"] == 1 and fast["images"].shape[0] == 3
    _assert_same_batch(fast, collate(list(batch)))
    ds_all = ManifestDataset(tmp_path / "p", tmp_path / "root", on_error="drop")
    assert collate(ds_all.__getitems__([1])) == {"sample_id": [], "dropped": 1}


def test_a_batch_of_mixed_image_sizes_is_a_clear_error(tmp_path: Path) -> None:
    write_synthetic(tmp_path / "p", tmp_path / "root", 3, byte_ranges=False)
    table = pq.read_table(tmp_path / "p" / "manifest.parquet").to_pylist()
    for camera in table[1]["context_frames"][0]["cameras"]:  # anchor 1's cameras are smaller
        camera.update(width=64, height=48)
        (tmp_path / "root" / camera["uri"]).write_bytes(jpeg(64, 48, seed=99))
    pq.write_table(pa.Table.from_pylist(table, schema=MANIFEST), tmp_path / "p" / "manifest.parquet")
    ds = ManifestDataset(tmp_path / "p", tmp_path / "root", spec=ImageSpec(scale=1.0), image_dtype="uint8")
    batch = ds.__getitems__([0, 1])
    first, second = batch[0], batch[1]
    assert first is not None and second is not None
    assert first["images"].shape[-2:] == (64, 96) and second["images"].shape[-2:] == (48, 64)
    with pytest.raises(InputError, match=r"cannot batch 'images'.*shapes"):
        collate(batch)
    assert collate(ds.__getitems__([1]))["images"].shape == (1, 2, 3, 48, 64)


def test_a_dataset_says_its_partition_contract_and_length(pave_out: Path, pave_root: Path) -> None:
    ds = ManifestDataset(pave_out / "dataset=pave/model=tiny-ssr/split=train/hz=10", pave_root)
    assert repr(ds) == (f"ManifestDataset('dataset=pave/model=tiny-ssr/split=train/hz=10', contract='tiny-ssr', "
                        f"builder='tiny-ssr', len={len(ds)})")


def test_yaw_rate_is_the_turn_rate_of_the_direction_of_travel() -> None:
    from tsfreq.training.data.samples import yaw_rate

    # 10 m/s along x with 2 m/s^2 to the left: the direction of travel turns left at 0.2 rad/s
    assert yaw_rate(10.0, 0.0, 0.0, 2.0) == pytest.approx(0.2)
    # the same motion seen in a frame rotated by 30 degrees: the rate does not depend on the frame
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert yaw_rate(10 * c, 10 * s, -2 * s, 2 * c) == pytest.approx(0.2)
    assert yaw_rate(10.0, 0.0, 1.5, 0.0) == 0.0  # braking or accelerating straight: no turn
    assert yaw_rate(0.1, 0.0, 0.0, 2.0) == 0.0  # standing: no direction of travel to turn
    assert math.isnan(yaw_rate(10.0, 0.0, float("nan"), 0.0))
