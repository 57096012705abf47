"""verify: check every file a build wrote against the data and the records, and optionally rebuild.

:func:`verify_hashes` checks, per partition listed in ``release.json``: both Parquet
files' sha256 against the sidecar and the release, the sidecar's sha256 against the
release, the content hashes recomputed from the rows, and every count and key the
sidecar and the release record (rows, dropped rows, drops by reason, the partition keys
in the path, the sidecar and the rows themselves, the contract's name, the frequency
among the recorded options, the inputs). Per dataset: the sha256 of the timeline,
poses, ``index.json`` and ``build.json``, the timeline's row and scene counts and
content hash against ``index.json``, and the recorded build options against
``build.json``. Finally ``release.json`` itself must be byte for byte what its sidecars
and timeline files give, so no field of it can be edited unnoticed. Partitions on disk
but not in the release, or listed but missing, are failures too.

:func:`verify_rebuild` re-runs each recorded build (partitions grouped by the options in
their sidecars, contracts from the sidecars' contract records) into a scratch folder and
compares every partition's hashes with what is on disk.
"""

from __future__ import annotations

import contextlib
import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from tsfreq.errors import InputError, OutputError
from tsfreq.hashing import HASH_VERSION, content_hash_parquet
from tsfreq.io import canonical_json, file_sha256
from tsfreq.lazy import lazy_module
from tsfreq.manifests.layout import (
    DROPPED_FILE,
    MANIFEST_FILE,
    PARQUET_FILES,
    RELEASE_FILE,
    SIDECAR_FILE,
    parse_partition,
    timeline_rel,
)
from tsfreq.manifests.publish import JOURNAL_NAME, lock_holder, locked, recover
from tsfreq.manifests.roots import RootsLike, dataset_root
from tsfreq.manifests.sampling import canonical_hz
from tsfreq.records import (
    BuildRecord,
    IndexRecord,
    ReleaseRecord,
    SidecarRecord,
    check_record,
    load_json,
    read_record,
)
from tsfreq.timeline import timeline_dir

if TYPE_CHECKING:
    import pyarrow.compute as pc

    from tsfreq.manifests import builder
else:  # imported on first use: `tsfreq query` reads release.json through load_release alone (start-up time)
    pc = lazy_module("pyarrow.compute")
    builder = lazy_module("tsfreq.manifests.builder")

BUNDLE_OMITS = ("timeline.parquet", "poses.parquet")
"""Timeline files a release bundle leaves out (their sha256 stays in release.json)."""


@dataclass
class VerifyReport:
    checked: int = 0
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures


def load_release(out: Path) -> dict[str, Any]:
    if not out.is_dir():
        raise InputError(f"{out}: manifest folder not found")
    path = out / RELEASE_FILE
    if not path.is_file():
        raise InputError(f"{path}: no release.json (is {out} a tsfreq manifest folder?)")
    return read_record(path, ReleaseRecord)


def recover_before_reading(out: Path) -> list[str]:
    """Undo an interrupted publish in ``out`` so the previous build can be read (notes of what was done).

    Nothing is written unless a publish journal is present. A build that is publishing
    right now is an OutputError: wait for it.
    """
    out = Path(out)
    if not (out / JOURNAL_NAME).is_file():
        return []
    holder = lock_holder(out)
    if holder is not None:
        raise OutputError(f"{out}: a build is publishing right now (pid {holder.get('pid')} on "
                          f"{holder.get('host')}); verify once it has finished")
    with locked(out, "verify") as lock:
        return [*lock.notes, *recover(out)]


def _in_file_values(parquet: pq.ParquetFile, column: str) -> list[Any]:
    """The distinct values of ``column`` where the file has it (one column read, not the table)."""
    if column not in parquet.schema_arrow.names:
        return []
    return pc.unique(parquet.read(columns=[column])[column]).to_pylist()


def _check_partition(out: Path, rel: str, entry: dict[str, Any], release: dict[str, Any],
                     fail: Callable[[str], None]) -> None:
    folder = out / rel
    sidecar_path = folder / SIDECAR_FILE
    if file_sha256(sidecar_path) != entry.get("files", {}).get(SIDECAR_FILE):
        fail(f"{SIDECAR_FILE} differs from the sha256 in release.json")
    try:
        sidecar = read_record(sidecar_path, SidecarRecord, SIDECAR_FILE)
    except InputError as exc:
        fail(str(exc))
        return
    keys = parse_partition(rel).as_record()
    part = sidecar.get("partition", {})
    if part != keys:
        fail(f"{SIDECAR_FILE} names partition {part}, the folder is {keys}")
    for key in ("dataset", "model", "split", "hz", "rows", "dropped_rows", "content_hash", "dropped_content_hash"):
        expected = keys[key] if key in keys else sidecar.get(key)
        if entry.get(key) != expected:
            fail(f"release.json {key} = {entry.get(key)!r}, the partition has {expected!r}")
    if sidecar.get("content_hash_version", 1) != HASH_VERSION:
        fail(f"content hashes were computed with content-hash v{sidecar.get('content_hash_version', 1)}, this "
             f"tsfreq computes v{HASH_VERSION}; rebuild the partition with this tsfreq")
    files: dict[str, pq.ParquetFile] = {}
    for name in PARQUET_FILES:
        path = folder / name
        if not path.is_file():
            fail(f"{name} missing")
            continue
        digest = file_sha256(path)
        if digest != sidecar.get("files", {}).get(name) or digest != entry.get("files", {}).get(name):
            fail(f"{name} sha256 does not match its sidecar / release.json")
            continue
        hash_key = "content_hash" if name == MANIFEST_FILE else "dropped_content_hash"
        try:  # streamed: a block of rows or one column at a time, never the whole file
            files[name] = pq.ParquetFile(path)
            if content_hash_parquet(path) != sidecar.get(hash_key):
                fail(f"{name} content hash does not match")
        except Exception as exc:  # a corrupt file is a verify failure, reported by name
            files.pop(name, None)
            fail(f"{name} cannot be read ({exc})")
    if MANIFEST_FILE in files:
        manifest = files[MANIFEST_FILE]
        if manifest.metadata.num_rows != sidecar.get("rows"):
            fail(f"manifest.parquet has {manifest.metadata.num_rows} rows, the sidecar says {sidecar.get('rows')}")
        for column in ("dataset", "model", "split"):
            values = _in_file_values(manifest, column)
            if values and values != [keys[column]]:
                fail(f"manifest.parquet column {column} holds {values}, the partition is {keys[column]!r}")
        hz_values = sorted({canonical_hz(v) for v in _in_file_values(manifest, "hz")})
        if hz_values and hz_values != [keys["hz"]]:
            fail(f"manifest.parquet column hz holds {hz_values}, the partition is {keys['hz']!r}")
    if DROPPED_FILE in files:
        dropped = files[DROPPED_FILE]
        if dropped.metadata.num_rows != sidecar.get("dropped_rows"):
            fail(f"dropped.parquet has {dropped.metadata.num_rows} rows, the sidecar says "
                 f"{sidecar.get('dropped_rows')}")
        by_reason = builder.reason_counts(dropped)
        if by_reason != sidecar.get("dropped_by_reason"):
            fail(f"dropped_by_reason {sidecar.get('dropped_by_reason')} in the sidecar, the rows give {by_reason}")
    contract = sidecar.get("contract") or {}
    if contract.get("name") != keys["model"]:
        fail(f"the sidecar's contract is {contract.get('name')!r}, the partition's model is {keys['model']!r}")
    options = sidecar.get("options")
    if options is None:  # a sidecar not written by build-manifest records no options to check
        options = {"dataset": keys["dataset"], "hz": [keys["hz"]], "val_hz": keys["hz"], "models": None}
    try:
        check_record(BuildRecord, options, f"{SIDECAR_FILE}: options")
    except InputError as exc:
        fail(str(exc))
        return
    hz_options = [options.get("val_hz") or max(options.get("hz", ["0"]), key=float)] if keys["split"] == builder.VAL \
        else options.get("hz", [])
    if options.get("dataset") != keys["dataset"] or keys["hz"] not in hz_options:
        fail(f"the sidecar's options (dataset {options.get('dataset')!r}, hz {hz_options}) do not produce this "
             "partition")
    models = options.get("models")
    if models is not None and keys["model"] not in models:
        fail(f"the sidecar's options list models {models}, not {keys['model']!r}")
    dataset = release.get("datasets", {}).get(keys["dataset"], {})
    if sidecar.get("inputs") != dataset.get("inputs"):
        fail("the sidecar's inputs differ from the dataset's inputs in release.json")


def _check_timeline(out: Path, name: str, meta: dict[str, Any], bundle: bool,
                    fail: Callable[[str], None]) -> None:
    folder = timeline_dir(out, name)
    files = meta.get("files") or {}
    for file, digest in sorted(files.items()):
        path = folder / file
        if file not in builder.TIMELINE_FILES:
            fail(f"release.json lists {file}, not a timeline file")
        elif not path.is_file():
            if not (bundle and file in BUNDLE_OMITS):
                fail(f"{file} missing")
        elif file_sha256(path) != digest:
            fail(f"{file} sha256 does not match release.json")
    if "build.json" in files:
        try:
            if read_record(folder / "build.json", BuildRecord, "build.json") != meta.get("build"):
                fail("build.json differs from the build options in release.json")
        except InputError as exc:
            fail(str(exc))
    if "index.json" not in files:  # not written by `tsfreq index` / build-manifest: nothing to compare
        return
    try:
        index = read_record(folder / "index.json", IndexRecord, "index.json")
    except InputError as exc:
        fail(str(exc))
        return
    inputs = meta.get("inputs", {})
    if index.get("content_hash_version", 1) != HASH_VERSION:
        fail(f"index.json content hashes are content-hash v{index.get('content_hash_version', 1)}, this tsfreq "
             f"computes v{HASH_VERSION}; index and build again with this tsfreq")
    if index.get("timeline_content_hash") != inputs.get("timeline_content_hash"):
        fail("index.json timeline content hash differs from the inputs in release.json")
    if index.get("fingerprint") != inputs.get("fingerprint"):
        fail("index.json input fingerprint differs from the inputs in release.json")
    for file, digest in (index.get("files") or {}).items():
        if files.get(file) != digest:
            fail(f"index.json sha256 of {file} differs from release.json")
    timeline = _table_facts(folder / "timeline.parquet", fail)
    if timeline is not None:
        rows, scenes, digest = timeline
        if rows != index.get("frames"):
            fail(f"timeline.parquet has {rows} frames, index.json says {index.get('frames')}")
        if scenes != index.get("scenes"):
            fail(f"timeline.parquet has {scenes} scenes, index.json says {index.get('scenes')}")
        if digest != index.get("timeline_content_hash"):
            fail("timeline.parquet content hash does not match index.json")
    poses = _table_facts(folder / "poses.parquet", fail)
    if poses is not None and (poses[0] != index.get("poses") or poses[2] != index.get("poses_content_hash")):
        fail("poses.parquet rows or content hash do not match index.json")


def _table_facts(path: Path, fail: Callable[[str], None]) -> tuple[int, int, str] | None:
    """(rows, scenes, content hash) of a timeline file, read a column at a time; None if absent or unreadable."""
    if not path.is_file():
        return None
    try:
        parquet = pq.ParquetFile(path)
        names = parquet.schema_arrow.names
        scenes = len(pc.unique(parquet.read(columns=["scene_id"])["scene_id"])) if "scene_id" in names else -1
        return parquet.metadata.num_rows, scenes, content_hash_parquet(path)
    except (OSError, pa.ArrowException) as exc:
        fail(f"{path.name} cannot be read ({exc})")
        return None


def _check_release_bytes(out: Path, release: dict[str, Any], bundle: bool, fail: Callable[[str], None]) -> None:
    """``release.json`` must be exactly what the sidecars and timeline files on disk give."""
    sources = {rel: out / rel for rel in builder.list_partitions(out)}
    datasets = {p["dataset"] for p in release.get("partitions", []) if isinstance(p, dict) and "dataset" in p}
    try:
        expected = builder.release_record(sources, {d: timeline_dir(out, d) for d in datasets})
    except (InputError, KeyError, TypeError, ValueError, OSError) as exc:
        fail(f"cannot be rebuilt from the sidecars ({exc})")
        return
    expected["tsfreq_version"] = release.get("tsfreq_version")  # informational; checked against the sidecars
    if bundle:  # a bundle leaves the timeline Parquet files out; their recorded sha256 stands
        for name, meta in expected["datasets"].items():
            recorded = release.get("datasets", {}).get(name, {}).get("files", {})
            meta["files"].update({f: recorded[f] for f in BUNDLE_OMITS if f in recorded})
    if canonical_json(expected) != (out / RELEASE_FILE).read_bytes():
        fail("differs from what its partition sidecars and timeline files give (was it edited?)")


def verify_hashes(out: Path, bundle: bool | None = None) -> VerifyReport:
    """Every check of the module docstring on the manifest folder ``out``.

    ``bundle``: ``out`` is an extracted release bundle, which leaves the timeline Parquet
    files out (default: it is one if it holds a ``CARD.md``). ``checked`` counts partitions.
    """
    if bundle is None:
        bundle = (Path(out) / "CARD.md").is_file()
    try:
        release = load_release(out)
    except InputError as exc:
        if (Path(out) / RELEASE_FILE).is_file():  # there, but broken: a failed check, not bad usage
            return VerifyReport(failures=[f"release.json: {exc}"])
        raise
    report = VerifyReport()
    listed = {p.get("path"): p for p in release.get("partitions", []) if isinstance(p, dict)}
    on_disk = set(builder.list_partitions(out))
    for rel in sorted(on_disk - set(listed)):
        report.failures.append(f"{rel}: partition on disk but not in release.json")
    versions: set[str] = set()

    def failer(prefix: str) -> Callable[[str], None]:
        return lambda msg: report.failures.append(f"{prefix}: {msg}")

    for path, entry in sorted(listed.items(), key=lambda kv: str(kv[0])):
        report.checked += 1
        if not isinstance(path, str) or path not in on_disk:
            report.failures.append(f"{path}: listed in release.json but missing")
            continue
        _check_partition(out, path, entry, release, failer(path))
        with contextlib.suppress(InputError, AttributeError):
            version = load_json(out / path / SIDECAR_FILE).get("tsfreq_version")
            if version is not None:
                versions.add(str(version))
    for name, meta in sorted(release.get("datasets", {}).items()):
        _check_timeline(out, name, meta, bundle, failer(timeline_rel(name)))
    if versions and release.get("tsfreq_version") not in versions:
        report.failures.append(f"release.json: tsfreq_version {release.get('tsfreq_version')!r} is not the version "
                               f"that built any partition ({sorted(map(str, versions))})")
    _check_release_bytes(out, release, bundle, lambda msg: report.failures.append(f"release.json: {msg}"))
    return report


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def contracts_toml(records: list[dict[str, Any]]) -> str:
    """A contracts file defining exactly the contracts of ``records`` (sidecar contract records)."""
    lines = []
    for record in records:
        lines.append(f"[{json.dumps(record['name'])}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in sorted(record.items()) if k != "name" and v is not None]
        lines.append("")
    return "\n".join(lines)


def verify_rebuild(out: Path, roots: RootsLike = None, reindex: bool = False) -> VerifyReport:
    """Rebuild each recorded build from its options and compare with ``out``.

    Partitions are grouped by the build options in their sidecars (a folder can hold
    several builds of one dataset); each group is rebuilt with the contracts recorded in
    its sidecars, so a build made with ``--contracts FILE`` rebuilds without the file. By
    default each group is rebuilt from the timeline recorded in ``out`` (the operators are
    checked; the timeline itself is checked by :func:`verify_hashes`); with ``reindex``,
    or where the folder holds no timeline (a release bundle), from the raw inputs, read
    from ``roots`` or, by default, the recorded root.
    """
    release = load_release(out)
    report = VerifyReport()
    groups: dict[bytes, list[str]] = {}
    sidecars: dict[str, dict[str, Any]] = {}
    on_disk = set(builder.list_partitions(out))
    for entry in release.get("partitions", []):
        rel = entry["path"]
        if rel not in on_disk:
            raise InputError(f"{out / RELEASE_FILE}: partition {rel!r} is not in the folder; run `tsfreq verify`")
        sidecars[rel] = read_record(out / rel / SIDECAR_FILE, SidecarRecord)
        options = sidecars[rel].get("options")
        check_record(BuildRecord, options, f"{out / rel / SIDECAR_FILE}: options")
        if not isinstance(sidecars[rel].get("contract"), dict):
            raise InputError(f"{out / rel / SIDECAR_FILE}: field contract: expected an object, got nothing")
        groups.setdefault(canonical_json(options), []).append(rel)
    for key, rels in sorted(groups.items()):
        record = json.loads(key)
        dataset = record["dataset"]
        stored = timeline_dir(out, dataset)
        from_timeline = not reindex and (stored / "timeline.parquet").is_file()
        root = None
        if record.get("source") != "bundled-sample" and not from_timeline:
            root = dataset_root(out, dataset, roots, what="verify --rebuild")
        split_file = (record.get("index") or {}).get("split_file")
        if split_file:
            raise InputError(f"dataset={dataset} used a split file ({split_file}); rebuild it with build-manifest")
        with tempfile.TemporaryDirectory(prefix="tsfreq-rebuild-") as scratch:
            contracts_file = None
            if record.get("contracts_file"):
                contracts_file = Path(scratch) / "contracts.toml"
                unique = {sidecars[r]["contract"]["name"]: sidecars[r]["contract"] for r in rels}
                contracts_file.write_text(contracts_toml(list(unique.values())))
            options = builder.BuildOptions.from_record(record, Path(scratch) / "out", root, contracts_file)
            if from_timeline:
                options.timeline = stored
            rebuilt = builder.build_manifests(options)
            by_path = {p.path: p for p in rebuilt.partitions}
            for rel in rels:
                report.checked += 1
                part = by_path.get(rel)
                entry = next(p for p in release["partitions"] if p["path"] == rel)
                if part is None:
                    report.failures.append(f"{rel}: its recorded options do not rebuild it")
                    continue
                if part.content_hash != entry["content_hash"]:
                    report.failures.append(f"{rel}: rebuilt content hash differs")
                for name in PARQUET_FILES:
                    if file_sha256(options.out / rel / name) != entry["files"][name]:
                        report.failures.append(f"{rel}: rebuilt {name} is not byte-identical")
    return report
