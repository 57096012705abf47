"""Bundled sample data: each native dataset's sample generator, run once into a cache folder.

The generators (``tsfreq.sample_data.pave``, ``.nuscenes``, ``.waymo``) write a small
synthetic dataset in the native layout with the release's real quirks, for the tests,
the benchmarks and the bundled samples; :data:`GENERATORS` is their registry.

Commands use the sample when ``--root`` is omitted. The cache folder is
``$TSFREQ_CACHE_DIR`` if set, else ``~/.cache/tsfreq``; each sample lives under a name
that includes its generator version, so a changed generator never reuses a stale copy.
Generation goes to a temporary folder that is renamed into place when complete.
"""

from __future__ import annotations

import importlib
import os
import shutil
import tempfile
from pathlib import Path
from types import ModuleType

from tsfreq.adapters import dataset_info
from tsfreq.errors import OptionError

GENERATORS: dict[str, str] = {
    "pave": "tsfreq.sample_data.pave",
    "nuscenes": "tsfreq.sample_data.nuscenes",
    "waymo": "tsfreq.sample_data.waymo",
}
"""Dataset name -> the module whose ``generate(out) -> root`` writes its native-layout sample."""


def generator(dataset: str) -> ModuleType:
    """The sample generator of ``dataset`` (an unknown dataset or one without a sample: OptionError)."""
    dataset_info(dataset)
    module = GENERATORS.get(dataset)
    if module is None:
        raise OptionError(f"--dataset {dataset} has no bundled sample: give its --root")
    return importlib.import_module(module)


def cache_dir() -> Path:
    configured = os.environ.get("TSFREQ_CACHE_DIR")
    return Path(configured) if configured else Path.home() / ".cache" / "tsfreq"


def write_sample(dataset: str, out: Path) -> Path:
    """Write the sample of ``dataset`` under ``out`` and return its dataset root."""
    module = generator(dataset)
    root: Path = module.generate(Path(out))
    return root


def bundled_root(dataset: str) -> Path:
    """The cached sample of ``dataset``, generated on first use."""
    module = generator(dataset)
    version = getattr(module, "GENERATOR_VERSION", 1)
    target = cache_dir() / "samples" / f"{dataset}-v{version}"
    marker = target / ".complete"
    if not marker.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dataset}-", dir=target.parent))
        try:
            root = Path(module.generate(tmp))
            (tmp / ".root").write_text(str(root.relative_to(tmp)))
            (tmp / ".complete").write_text("ok\n")
            if target.exists():
                shutil.rmtree(target)
            os.replace(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return target / (target / ".root").read_text().strip()
