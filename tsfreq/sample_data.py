"""Bundled sample data: each dataset's fixture generator, run once into a cache folder.

Commands use the sample when ``--root`` is omitted. The cache folder is
``$TSFREQ_CACHE_DIR`` if set, else ``~/.cache/tsfreq``; each sample lives under a name
that includes its generator version, so a changed generator never reuses a stale copy.
Generation goes to a temporary folder that is renamed into place when complete.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from tsfreq.adapters import fixture_module


def cache_dir() -> Path:
    configured = os.environ.get("TSFREQ_CACHE_DIR")
    return Path(configured) if configured else Path.home() / ".cache" / "tsfreq"


def write_sample(dataset: str, out: Path) -> Path:
    """Write the sample of ``dataset`` under ``out`` and return its dataset root."""
    module = fixture_module(dataset)
    root: Path = module.generate(Path(out))
    return root


def bundled_root(dataset: str) -> Path:
    """The cached sample of ``dataset``, generated on first use."""
    module = fixture_module(dataset)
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
