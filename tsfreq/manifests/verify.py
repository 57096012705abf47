"""verify: re-hash every partition of a manifest folder and, optionally, rebuild and compare.

Checks, per partition listed in ``release.json``: both Parquet files' sha256 against the
sidecar and the release, the sidecar's own sha256 against the release, and the content
hash recomputed from the rows. Partitions on disk but not in the release, or listed but
missing, are failures too. ``rebuild`` re-runs each dataset's recorded build into a
scratch folder and compares every partition's hashes with what is on disk.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from tsfreq.adapters import IndexOptions
from tsfreq.errors import InputError
from tsfreq.hashing import content_hash
from tsfreq.io import file_sha256
from tsfreq.manifests.builder import BuildOptions, build_manifests, list_partitions, parse_hz


@dataclass
class VerifyReport:
    checked: int = 0
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures


def load_release(out: Path) -> dict[str, Any]:
    if not out.is_dir():
        raise InputError(f"{out}: manifest folder not found")
    path = out / "release.json"
    if not path.is_file():
        raise InputError(f"{path}: no release.json (is {out} a tsfreq manifest folder?)")
    try:
        release: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc
    return release


def verify_hashes(out: Path) -> VerifyReport:
    release = load_release(out)
    report = VerifyReport()
    listed = {p["path"]: p for p in release.get("partitions", [])}
    on_disk = set(list_partitions(out))
    for rel in sorted(on_disk - set(listed)):
        report.failures.append(f"{rel}: partition on disk but not in release.json")
    for rel, entry in sorted(listed.items()):
        report.checked += 1
        folder = out / rel
        if rel not in on_disk:
            report.failures.append(f"{rel}: listed in release.json but missing")
            continue
        sidecar_path = folder / "manifest.json"
        if file_sha256(sidecar_path) != entry["files"].get("manifest.json"):
            report.failures.append(f"{rel}: manifest.json differs from the sha256 in release.json")
        try:
            sidecar = json.loads(sidecar_path.read_text())
        except json.JSONDecodeError:
            report.failures.append(f"{rel}: manifest.json is not valid JSON")
            continue
        for name in ("manifest.parquet", "dropped.parquet"):
            path = folder / name
            if not path.is_file():
                report.failures.append(f"{rel}: {name} missing")
                continue
            digest = file_sha256(path)
            if digest != sidecar["files"].get(name) or digest != entry["files"].get(name):
                report.failures.append(f"{rel}: {name} sha256 does not match its sidecar / release.json")
                continue
            hash_key = "content_hash" if name == "manifest.parquet" else "dropped_content_hash"
            try:
                recomputed = content_hash(pq.read_table(path))
            except Exception as exc:  # a corrupt file is a verify failure, reported by name
                report.failures.append(f"{rel}: {name} cannot be read ({exc})")
                continue
            if recomputed != sidecar[hash_key] or recomputed != entry[hash_key]:
                report.failures.append(f"{rel}: {name} content hash does not match")
    return report


def verify_rebuild(out: Path, roots: dict[str, Path] | None = None) -> VerifyReport:
    """Rebuild each dataset from its recorded options and compare with ``out``."""
    release = load_release(out)
    report = VerifyReport()
    roots = roots or {}
    listed = {p["path"]: p for p in release.get("partitions", [])}
    for dataset, meta in sorted(release.get("datasets", {}).items()):
        build = meta.get("build")
        if not build:
            report.failures.append(f"dataset={dataset}: no recorded build options; cannot rebuild")
            continue
        root = roots.get(dataset)
        if build["source"] != "bundled-sample" and root is None:
            raise InputError(f"dataset={dataset} was built from a dataset root: pass --root to rebuild it")
        idx = build["index"]
        split_file = idx.get("split_file")
        if split_file:
            raise InputError(f"dataset={dataset} used a split file ({split_file}); rebuild it with build-manifest")
        options = BuildOptions(
            dataset=dataset,
            hz=parse_hz(",".join(build["hz"])),
            out=Path(),
            root=root if build["source"] != "bundled-sample" else None,
            models=build["models"],
            phase_s=build["phase_s"],
            phases=build["phases"],
            val_hz=float(build["val_hz"]) if build["val_hz"] else None,
            tolerance_factor=build["tolerance_factor"],
            index=IndexOptions(
                val_fraction=idx["val_fraction"],
                on_corrupt=idx["on_corrupt"],
                extra={k: v for k, v in idx.items() if k not in ("val_fraction", "on_corrupt", "split_file")},
            ),
        )
        with tempfile.TemporaryDirectory(prefix="tsfreq-rebuild-") as scratch:
            options.out = Path(scratch)
            rebuilt = build_manifests(options)
            for part in rebuilt.partitions:
                report.checked += 1
                entry = listed.get(part.path)
                if entry is None:
                    report.failures.append(f"{part.path}: rebuilt but absent from {out}")
                    continue
                if part.content_hash != entry["content_hash"]:
                    report.failures.append(f"{part.path}: rebuilt content hash differs")
                for name in ("manifest.parquet", "dropped.parquet"):
                    if file_sha256(Path(scratch) / part.path / name) != entry["files"][name]:
                        report.failures.append(f"{part.path}: rebuilt {name} is not byte-identical")
    return report
