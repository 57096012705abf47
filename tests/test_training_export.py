"""tsfreq export autovla: per-sample JSON in the AutoVLA input contract, chat messages, templates, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from tsfreq.cli import app
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.contracts import load_contracts
from tsfreq.schema import MANIFEST
from tsfreq.training.autovla.export import DEFAULT_TEMPLATE, TemplateError, export_autovla, load_template

VIEWS = ["front", "front_left", "front_right"]


@pytest.fixture(scope="module")
def pave_out(pave_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pave-autovla")
    build_manifests(BuildOptions(dataset="pave", hz=[2.0], out=out, models=["autovla"], root=pave_root))
    return out


def partition(out: Path, split: str = "train", hz: str = "2") -> Path:
    return out / f"dataset=pave/model=autovla/split={split}/hz={hz}"


def load_samples(folder: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((folder / "samples").glob("*.json"))]


def test_one_json_per_sample_with_the_autovla_inputs_of_its_row(pave_out: Path, pave_root: Path, tmp_path: Path) -> None:
    p = partition(pave_out)
    report = export_autovla(p, pave_root, tmp_path / "x")
    rows = {r["sample_id"]: r for r in pq.read_table(p / "manifest.parquet").to_pylist()}
    samples = load_samples(tmp_path / "x")
    assert report.samples == len(samples) == len(rows) > 0
    for s in samples:
        row = rows[s["sample_id"]]
        frames = sorted(row["context_frames"], key=lambda f: f["offset_s"])
        assert s["frame_offsets_s"] == [-1.5, -1.0, -0.5, 0.0] and s["views"] == VIEWS
        for v, view in enumerate(VIEWS):
            assert [Path(x).name for x in s["images"][view]] == [Path(f["cameras"][v]["uri"]).name for f in frames]
            assert all(Path(x).is_absolute() and Path(x).is_file() for x in s["images"][view])
        assert s["speed"] == pytest.approx(row["speed"]) and s["acceleration"] == pytest.approx(row["ax"])
        assert s["instruction"] == DEFAULT_TEMPLATE["instructions"][row["command"]]
        assert s["trajectory"]["poses"] == [[q["x"], q["y"], q["heading"]] for q in row["future"]]
        assert s["trajectory"]["dt_s"] == pytest.approx([0.5 * (i + 1) for i in range(10)])
    summary = json.loads((tmp_path / "x" / "export.json").read_text())
    assert summary["samples"] == len(samples) and summary["template"] == "default"


def test_chat_messages_interleave_view_labels_with_their_frames(pave_out: Path, pave_root: Path, tmp_path: Path) -> None:
    export_autovla(partition(pave_out), pave_root, tmp_path / "x")
    s = load_samples(tmp_path / "x")[0]
    system, user, assistant = s["messages"]
    assert [m["role"] for m in s["messages"]] == ["system", "user", "assistant"]
    assert system["content"][0]["type"] == "text"
    images = [c for c in user["content"] if c["type"] == "image"]
    assert [c["path"] for c in images] == [p for v in VIEWS for p in s["images"][v]]
    assert all(c["image"] == c["path"] for c in images)
    texts = [c["text"] for c in user["content"] if c["type"] == "text"]
    assert len(texts) == 4 and texts[0].startswith("Front camera, 4 frames 0.5 s apart")
    assert f"{s['speed']:.1f} m/s" in texts[-1] and s["instruction"] in texts[-1]
    x, y, h = s["trajectory"]["poses"][0]
    assert assistant["content"][0]["text"].startswith(f"({x:.2f}, {y:.2f}, {h:.3f})")


def test_a_template_file_replaces_the_wording(pave_out: Path, pave_root: Path, tmp_path: Path) -> None:
    template = tmp_path / "prompt.toml"
    template.write_text('system = "SYS"\nuser = "v={speed:.3f} a={acceleration:+.1f} do {instruction}"\n'
                        'assistant = "PLAN {trajectory}"\n[instructions]\nstraight = "go on"\nleft = "go on"\n'
                        'right = "go on"\nunknown = "go on"\n[views]\nfront = "F"\n')
    export_autovla(partition(pave_out), pave_root, tmp_path / "x", template)
    s = load_samples(tmp_path / "x")[0]
    assert s["messages"][0]["content"][0]["text"] == "SYS"
    assert s["messages"][1]["content"][-1]["text"] == f"v={s['speed']:.3f} a={s['acceleration']:+.1f} do go on"
    assert s["messages"][1]["content"][0]["text"].startswith("F camera")
    assert s["messages"][2]["content"][0]["text"].startswith("PLAN (")


def test_bad_templates_are_clear_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('user = "speed {velocity}"\n')
    with pytest.raises(TemplateError, match=r"unknown placeholder \{velocity\}"):
        load_template(bad)
    bad.write_text('prompt = "x"\n')
    with pytest.raises(TemplateError, match="unknown key 'prompt'"):
        load_template(bad)
    with pytest.raises(TemplateError, match="file not found"):
        load_template(tmp_path / "missing.toml")


def _autovla_shard_partition(folder: Path, root: Path) -> list[bytes]:
    """Two AutoVLA anchors whose 3 views x 4 frames are JPEG byte ranges inside one shard."""
    contract = load_contracts()["autovla"]
    root.mkdir(parents=True)
    shard, blobs, rows = bytearray(b"\x00" * 21), [], []
    for a in range(2):
        t_us = 2_000_000 + a * 500_000
        frames = []
        for f, offset in enumerate(contract.context_offsets_s):
            cams = []
            for v, role in enumerate(VIEWS):
                data = cv2.imencode(".jpg", np.full((32, 48, 3), 40 * f + v, np.uint8))[1].tobytes()
                cams.append({"name": role.upper(), "role": role, "uri": "seg.tfrecord", "t_us": t_us, "width": 48,
                             "height": 32, "byte_offset": len(shard), "byte_length": len(data)})
                shard += data + b"\x01\x02\x03"
                blobs.append(data)
            frames.append({"offset_s": offset, "frame": a * 5 + f, "t_us": t_us + int(offset * 1e6), "cameras": cams})
        future = [{"dt_s": 0.5 * (i + 1), "x": float(i), "y": 0.0, "heading": 0.0, "vx": 1.0, "vy": 0.0, "ax": 0.0,
                   "ay": 0.0} for i in range(10)]
        rows.append({"sample_id": f"waymo/seg/{t_us}", "dataset": "waymo", "split": "train", "scene_id": "seg",
                     "model": "autovla", "hz": 2.0, "replica": 0, "phase_s": 0.0, "grid_t_us": t_us,
                     "snap_error_us": 0, "frame": a * 5 + 3, "t_us": t_us, "source_id": None, "context_frames": frames,
                     "recon_frame": None, "calibrations": [], "history": future[:1], "future": future,
                     "command": "left", "command_source": "wod_intent", "speed": 3.0, "vx": 3.0, "vy": 0.0,
                     "ax": -0.5, "ay": 0.0, "x": None, "y": None, "yaw": None})
    (root / "seg.tfrecord").write_bytes(bytes(shard))
    folder.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST), folder / "manifest.parquet")
    (folder / "_manifest.json").write_text(json.dumps({"contract": contract.as_record(),
                                                      "partition": {"model": "autovla", "dataset": "waymo"}}))
    return blobs


def test_byte_range_frames_are_extracted_once_to_files(tmp_path: Path) -> None:
    blobs = _autovla_shard_partition(tmp_path / "p", tmp_path / "root")
    report = export_autovla(tmp_path / "p", tmp_path / "root", tmp_path / "x")
    assert report.images_extracted == len(blobs) == 24
    s = load_samples(tmp_path / "x")[1]
    paths = [p for v in VIEWS for p in s["images"][v]]
    order = [f * 3 + v for v in range(3) for f in range(4)]  # blobs were written frame-major
    assert [Path(p).read_bytes() for p in paths] == [blobs[12 + i] for i in order]
    assert s["instruction"] == DEFAULT_TEMPLATE["instructions"]["left"] and s["acceleration"] == -0.5


def test_export_without_a_root_for_a_non_sample_build_is_an_error(tmp_path: Path) -> None:
    _autovla_shard_partition(tmp_path / "p", tmp_path / "root")
    with pytest.raises(Exception, match="pass the dataset root"):
        export_autovla(tmp_path / "p", None, tmp_path / "x")


def test_cli_exports_every_autovla_partition_of_a_manifest_folder(pave_out: Path, pave_root: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["export", "autovla", str(pave_out), "--to", str(tmp_path / "x"), "--root",
                                 str(pave_root), "--json"])
    assert result.exit_code == 0, result.output
    done = json.loads(result.stdout)
    assert {Path(d["to"]).relative_to(tmp_path / "x").as_posix() for d in done} == {
        "dataset=pave/model=autovla/split=train/hz=2", "dataset=pave/model=autovla/split=val/hz=2"}
    assert all(d["samples"] == len(load_samples(Path(d["to"]))) for d in done)
    bad = runner.invoke(app, ["export", "autovla", str(tmp_path / "nowhere"), "--to", str(tmp_path / "y")])
    assert bad.exit_code == 2 and "not a manifest folder" in bad.output


def test_export_needs_no_torch() -> None:
    code = ("import sys; sys.modules['torch'] = None\n"
            "import tsfreq.training.autovla.export, tsfreq.cli\n"
            "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
