"""Dataset roots: where a build's inputs live, recorded once and found the same way everywhere.

A manifest's uris are relative to its dataset's root. ``build-manifest`` records the root
it read (an absolute path, or none for the bundled sample) in
``OUT/timeline/dataset=<d>/build.json``; ``export``, ``ManifestDataset`` and ``verify
--rebuild`` find it there by default. To relocate, each takes the same form: ``--root
DATASET=DIR`` on the command line (repeatable), ``root={"pave": DIR}`` in Python, or a
single directory for a folder of one dataset. The order is: an explicit root for the
dataset, then the recorded root, then the bundled sample the partition was built from.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from tsfreq.errors import InputError, OptionError
from tsfreq.manifests.layout import timeline_rel
from tsfreq.records import BuildRecord, read_record
from tsfreq.storage import is_url

RootsLike = Path | str | Mapping[str, Path | str] | None
"""A root for every dataset (a path), one per dataset (a mapping), or None (the recorded ones)."""
ANY_DATASET = "*"


def parse_roots(items: list[str] | None) -> dict[str, Path]:
    """``--root DATASET=DIR`` options (a bare ``DIR`` applies to every dataset) as a mapping."""
    roots: dict[str, Path] = {}
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep:
            name, path = ANY_DATASET, item
        if not name.strip() or not path.strip():
            raise OptionError(f"--root {item!r}: use DATASET=DIR (or DIR for a folder of one dataset)")
        if name in roots:
            raise OptionError(f"--root: {name} given twice")
        roots[name.strip()] = Path(path)
    return roots


def explicit_root(dataset: str, root: RootsLike) -> Path | None:
    """The root ``root`` gives for ``dataset``, if any."""
    if root is None:
        return None
    if isinstance(root, (str, Path)):
        return Path(root)
    chosen = root.get(dataset, root.get(ANY_DATASET))
    return Path(chosen) if chosen is not None else None


def recorded_build(out: Path, dataset: str) -> dict[str, object] | None:
    """The build record of ``dataset`` in the manifest folder ``out`` (None if absent)."""
    path = Path(out) / timeline_rel(dataset) / "build.json"
    if not path.is_file():
        return None
    return read_record(path, BuildRecord)


def dataset_root(out: Path | None, dataset: str, root: RootsLike = None, what: str = "") -> Path:
    """The root of ``dataset`` for a manifest folder ``out`` (see the module docstring)."""
    given = explicit_root(dataset, root)
    if given is not None:
        return given
    build = recorded_build(out, dataset) if out is not None else None
    where = f"{what}: " if what else ""
    if build is not None:
        recorded = build.get("root")
        if isinstance(recorded, str) and is_url(recorded):  # a WOD-E2E root in object storage
            return Path(recorded)  # Path folds the '//'; tsfreq.storage.location() reads it back as the URL
        if isinstance(recorded, str):
            if not Path(recorded).is_dir():
                raise InputError(f"{where}dataset {dataset} was built from {recorded}, which is not there now; "
                                 f"pass --root {dataset}=DIR (root={{{dataset!r}: DIR}} in Python)")
            return Path(recorded)
        if build.get("source") == "bundled-sample":
            from tsfreq.sample_data import bundled_root

            return bundled_root(dataset)
    raise InputError(f"{where}no recorded root for dataset {dataset}; pass the dataset root: --root {dataset}=DIR "
                     f"(root={{{dataset!r}: DIR}} in Python); uris are relative to it")


def record_url_root(out: Path, dataset: str, root: str) -> None:
    """Put the URL ``root`` into ``OUT/timeline/dataset=<d>/build.json`` and rewrite release.json to match.

    The builder records ``Path(root).resolve()``, which turns a URL into a local-looking
    path; this restores the URL so ``verify --rebuild`` and the training datasets find the
    shards again. Nothing is written when the record already holds the URL. Call it with
    OUT locked (a remote OUT: on the local work folder, before the upload).
    """
    from tsfreq.io import atomic_write_json
    from tsfreq.manifests.builder import write_release
    from tsfreq.manifests.layout import RELEASE_FILE

    path = Path(out) / timeline_rel(dataset) / "build.json"
    record = recorded_build(out, dataset)
    if record is None or record.get("root") == root:
        return
    record["root"] = root
    atomic_write_json(path, record)
    if (Path(out) / RELEASE_FILE).is_file():
        write_release(Path(out))
