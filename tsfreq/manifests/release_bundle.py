"""Release bundles: one deterministic tar.gz of a verified manifest folder, and its reader.

A bundle holds every partition (manifest.parquet, _dropped.parquet, _manifest.json),
``release.json``, each dataset's ``timeline/dataset=<d>/index.json`` and ``build.json``
(what the manifests were built from, with which options; the timeline Parquet itself is
left out, since the manifests carry everything a trainer reads), and ``CARD.md``, a
human-readable card of the same facts. The same folder gives the same bytes on every
run: members are sorted, with fixed mtimes, owners and modes, and the gzip header has no
name or time. :func:`opened_release` lets every command that reads a manifest folder
(``verify``, ``stats``, ``query``) take a bundle instead, by extracting it to a
temporary folder after checking that every member is a plain file at a path a tsfreq
folder can contain, within :data:`MAX_MEMBERS` members and :data:`MAX_TOTAL_BYTES`.
:func:`verify_release` verifies a folder or a bundle; for a bundle the card is covered
too: it is rendered again from the bundle's own files and must equal ``CARD.md`` byte for
byte (every fact in it is a function of those files, so this is stronger than a hash).
"""

from __future__ import annotations

import contextlib
import gzip
import io
import json
import os
import re
import tarfile
import tempfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tsfreq.errors import InputError, OptionError, VerifyError
from tsfreq.io import file_sha256, output_errors, temp_file
from tsfreq.manifests.layout import PARTITION_FILE_PATTERN, PARTITION_FILES, RELEASE_FILE, timeline_rel
from tsfreq.manifests.roots import RootsLike
from tsfreq.manifests.verify import (
    VerifyReport,
    load_release,
    recover_before_reading,
    verify_hashes,
    verify_rebuild,
)
from tsfreq.records import IndexRecord, read_record

CARD_NAME = "CARD.md"
ARCHIVE_MTIME = 0  # every member's mtime: the bytes must not depend on when files were written
ARCHIVE_MEMBER = re.compile(
    rf"^({re.escape(RELEASE_FILE)}|{re.escape(CARD_NAME)}"
    r"|timeline/dataset=[^/]+/(index|build)\.json"
    rf"|{PARTITION_FILE_PATTERN})$"
)
"""The only paths a bundle may contain (no links, folders or anything outside the layout)."""
MAX_MEMBERS = 200_000
"""Most members an extracted bundle may have (a release of 2,048 partitions has about 6,200)."""
MAX_TOTAL_BYTES = 64 << 30
"""Most bytes an extracted bundle may hold in all (64 GiB)."""


@dataclass(frozen=True)
class BundleSummary:
    path: Path
    members: int
    partitions: int
    bytes: int
    sha256: str


def bundle_members(out: Path, release: dict[str, Any]) -> list[str]:
    """Relative paths of every file a bundle of ``out`` holds (the card excluded), sorted."""
    members = [RELEASE_FILE]
    for dataset in sorted(release.get("datasets", {})):
        for name in ("index.json", "build.json"):
            rel = f"{timeline_rel(dataset)}/{name}"
            if (out / rel).is_file():
                members.append(rel)
    for entry in release["partitions"]:
        members.extend(f"{entry['path']}/{name}" for name in PARTITION_FILES)
    return sorted(members)


def _json_block(value: Any) -> list[str]:
    return ["```json", json.dumps(value, indent=2, sort_keys=True), "```"]


def render_card(out: Path, release: dict[str, Any]) -> str:
    """The Markdown card: inputs and their fingerprints, build options, partitions with hashes."""
    lines = [
        "# tsfreq manifest release",
        "",
        f"Built by tsfreq {release.get('tsfreq_version')} (manifest schema v{release.get('manifest_schema_version')}).",
        "Check this bundle with `tsfreq verify <bundle>.tar.gz`; compare your copy of a dataset",
        "with the input fingerprints below before rebuilding with the recorded options.",
        "The timelines themselves are not in the bundle; `tsfreq index` rebuilds them from the inputs.",
        "",
    ]
    for dataset, meta in sorted(release.get("datasets", {}).items()):
        inputs = meta.get("inputs", {})
        index_path = out / timeline_rel(dataset) / "index.json"
        index = read_record(index_path, IndexRecord) if index_path.is_file() else {}
        lines += [f"## Dataset `{dataset}`", ""]
        if index:
            lines.append(
                f"Timeline: {index.get('frames')} frames in {index.get('scenes')} scenes, native "
                f"{index.get('native_rate_hz')} Hz; skipped while indexing: "
                + (", ".join(f"{k}={v}" for k, v in sorted(index.get("skipped", {}).items())) or "nothing")
                + "."
            )
            lines += [f"- {note}" for note in index.get("notes", [])]
            lines.append("")
        lines += [f"Timeline content hash: `{inputs.get('timeline_content_hash')}`", ""]
        lines += ["### Input fingerprint", "", *_json_block(inputs.get("fingerprint")), ""]
        lines += ["### Build options", "", *_json_block(meta.get("build")), ""]
        lines += [
            "### Partitions",
            "",
            "| model | split | hz | anchors | dropped | content hash | dropped content hash |",
            "|---|---|---:|---:|---:|---|---|",
        ]
        ordered = sorted(release["partitions"], key=lambda p: (p["model"], p["split"], float(p["hz"])))
        for p in ordered:
            if p["dataset"] == dataset:
                lines.append(
                    f"| {p['model']} | {p['split']} | {p['hz']} | {p['rows']} | {p['dropped_rows']} "
                    f"| `{p['content_hash']}` | `{p['dropped_content_hash']}` |"
                )
        lines.append("")
    lines += [
        "## Files",
        "",
        "sha256 of every file in this bundle except this card (also recorded in release.json",
        "and the partition sidecars).",
        "",
        "| file | sha256 |",
        "|---|---|",
    ]
    lines += [f"| `{rel}` | `{file_sha256(out / rel)}` |" for rel in bundle_members(out, release)]
    return "\n".join(lines) + "\n"


def _tar_info(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = ARCHIVE_MTIME
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def write_bundle(out: Path, to: Path) -> BundleSummary:
    """Verify ``out`` (every hash, as ``tsfreq verify``) and write its bundle to ``to``."""
    out, to = Path(out), Path(to)
    if to.is_dir():
        raise OptionError(f"--to {to}: is a folder; give the bundle's file name, e.g. {to / 'release.tar.gz'}")
    release = load_release(out)
    if not release.get("partitions"):
        raise InputError(f"{out}: release.json lists no partitions; nothing to release")
    report = verify_hashes(out)
    if not report.ok:
        shown = "; ".join(report.failures[:5])
        raise VerifyError(f"{out}: not released, {len(report.failures)} verify failure(s): {shown}")
    card = render_card(out, release).encode()
    members = bundle_members(out, release)
    with output_errors(to, "writing the bundle"):
        return _write_archive(out, to, release, members, card)


def _write_archive(out: Path, to: Path, release: dict[str, Any], members: list[str], card: bytes) -> BundleSummary:
    to.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_file(to.parent, to.name)
    try:
        with (
            os.fdopen(fd, "wb") as raw,
            gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=6) as gz,
            tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar,
        ):
            for rel in sorted([*members, CARD_NAME]):
                if rel == CARD_NAME:
                    tar.addfile(_tar_info(rel, len(card)), fileobj=io.BytesIO(card))
                    continue
                path = out / rel
                with open(path, "rb") as handle:
                    tar.addfile(_tar_info(rel, path.stat().st_size), fileobj=handle)
        os.replace(tmp, to)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return BundleSummary(to, len(members) + 1, len(release["partitions"]), to.stat().st_size, file_sha256(to))


def extract_bundle(archive: Path, dest: Path, max_members: int = MAX_MEMBERS,
                   max_bytes: int = MAX_TOTAL_BYTES) -> Path:
    """Extract a bundle into ``dest`` after checking every member; returns ``dest``.

    Refuses (InputError, naming the member) anything but regular files at paths of the
    tsfreq layout (so no link, absolute path or ``..`` can write outside ``dest``),
    duplicates, more than ``max_members`` members or ``max_bytes`` in all (checked from
    the headers before anything is written, and again while copying), and an archive
    without ``release.json``.
    """
    archive, dest = Path(archive), Path(dest)
    try:
        with tarfile.open(archive, mode="r:gz") as tar:
            members: list[tarfile.TarInfo] = []
            seen: set[str] = set()
            total = 0
            for member in tar:  # headers one by one: a huge member list is refused before it is all read
                if len(members) >= max_members:
                    raise InputError(f"{archive}: more than {max_members} members; not a tsfreq release bundle")
                if not member.isreg() or not ARCHIVE_MEMBER.match(member.name):
                    raise InputError(f"{archive}: member {member.name!r} is not part of a tsfreq release bundle")
                if member.name in seen:
                    raise InputError(f"{archive}: member {member.name!r} appears twice")
                total += member.size
                if total > max_bytes:
                    raise InputError(f"{archive}: members hold more than {max_bytes} bytes in all; refused")
                seen.add(member.name)
                members.append(member)
            if RELEASE_FILE not in seen:
                raise InputError(f"{archive}: no release.json (is this a `tsfreq release` bundle?)")
            for member in members:
                target = dest / member.name
                target.parent.mkdir(parents=True, exist_ok=True)
                source = tar.extractfile(member)
                assert source is not None  # regular files always have a reader
                with source, open(target, "wb") as handle:
                    copied = 0
                    for block in iter(lambda: source.read(1 << 20), b""):  # noqa: B023 - read in this iteration
                        copied += len(block)
                        if copied > member.size:
                            raise InputError(f"{archive}: member {member.name!r} is longer than its header says")
                        handle.write(block)
    except (tarfile.TarError, gzip.BadGzipFile, zlib.error, EOFError) as exc:
        raise InputError(f"{archive}: not a readable tar.gz release bundle ({exc})") from None
    return dest


def verify_card(folder: Path) -> list[str]:
    """Failures of an extracted bundle's card: it must be what :func:`render_card` gives for the bundle."""
    card = folder / CARD_NAME
    if not card.is_file():
        return [f"{CARD_NAME}: missing from the bundle"]
    try:
        expected = render_card(folder, load_release(folder)).encode()
    except (InputError, KeyError, TypeError, ValueError, OSError) as exc:
        return [f"{CARD_NAME}: cannot be rendered from the bundle ({exc})"]
    if card.read_bytes() != expected:
        return [f"{CARD_NAME}: differs from the card the bundle's files give (was it edited?)"]
    return []


def unlisted_members(folder: Path) -> list[str]:
    """Failures for files of an extracted bundle that its ``release.json`` does not account for."""
    try:
        listed = {*bundle_members(folder, load_release(folder)), CARD_NAME}
    except (InputError, KeyError, TypeError) as exc:
        return [f"{RELEASE_FILE}: cannot list the bundle's members ({exc})"]
    present = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    return [f"{rel}: in the bundle but not listed in release.json" for rel in sorted(present - listed)]


def verify_release(path: Path, rebuild: bool = False, roots: RootsLike = None, reindex: bool = False) -> VerifyReport:
    """``tsfreq verify``: every check on a manifest folder or a bundle, and with ``rebuild`` a rebuild.

    A folder whose last publish was interrupted is first recovered (reported in the notes).
    """
    path = Path(path)
    notes = recover_before_reading(path) if path.is_dir() else []
    with opened_release(path) as folder:
        bundle = folder != path
        report = verify_hashes(folder, bundle=bundle)
        report.notes = notes
        if bundle:
            report.failures.extend(verify_card(folder))
            report.failures.extend(unlisted_members(folder))
        if rebuild:
            again = verify_rebuild(folder, roots, reindex)
            report.checked += again.checked
            report.failures.extend(again.failures)
    return report


@contextlib.contextmanager
def opened_release(path: Path) -> Iterator[Path]:
    """A manifest folder for ``path``: the folder itself, or a bundle extracted to a temp dir."""
    path = Path(path)
    if path.is_dir():
        yield path
        return
    if not path.is_file():
        raise InputError(f"{path}: manifest folder or release bundle not found")
    with tempfile.TemporaryDirectory(prefix="tsfreq-bundle-") as scratch:
        yield extract_bundle(path, Path(scratch))
