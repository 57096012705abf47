"""``tsfreq report --html`` in a real headless browser: the page loads from a file with no console
errors and every embedded figure decodes.

Needs Chromium (Debian: ``apt-get install chromium``); skipped when no browser is found.
The page records on load how many ``<img>`` decoded (``data-figures-rendered`` of its body);
the browser's console messages come on stderr with ``--enable-logging=stderr``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")
pytest.importorskip("torch")

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _browser() -> str:
    for name in BROWSERS:
        found = shutil.which(name)
        if found:
            return found
    pytest.skip("no headless browser (chromium) found")


def _run(browser: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                           "--v=0", "--virtual-time-budget=5000", "--hide-scrollbars", *args],
                          capture_output=True, text=True, timeout=120, check=False)


def _page(tmp_path: Path) -> tuple[Path, int]:
    sys.path.insert(0, str(Path(__file__).parent))
    from test_evidence import planted

    from tsfreq.training.harness.report import write_report

    results, _ = planted(tmp_path)
    files = write_report(results, tmp_path / "report", resamples=200, compare="paper", html=True)
    assert files.html is not None
    return files.html, len(files.plots)


def test_the_report_page_loads_without_console_errors_and_renders_every_figure(tmp_path: Path) -> None:
    browser = _browser()
    page, figures = _page(tmp_path)
    text = page.read_text()
    assert "http://" not in text and "https://" not in text  # self-contained: nothing to fetch
    assert text.count("data:image/png;base64,") == figures > 0
    done = _run(browser, "--dump-dom", page.as_uri())
    assert done.returncode == 0, done.stderr[-2000:]
    body = re.search(r"<body[^>]*>", done.stdout)
    assert body is not None, done.stdout[:500]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(0)))
    assert attrs.get("figures") == str(figures) and attrs.get("figures-rendered") == str(figures), attrs
    assert attrs.get("errors") == ""
    console = [line for line in done.stderr.splitlines() if ":CONSOLE" in line]
    assert console == []
    assert "better" in done.stdout and "Paired evidence" in done.stdout and "Config and provenance" in done.stdout
    shot = tmp_path / "page.png"
    taken = _run(browser, f"--screenshot={shot}", "--window-size=1280,1600", page.as_uri())
    assert taken.returncode == 0 and shot.stat().st_size > 20_000


def test_the_page_check_sees_a_broken_figure_and_a_script_error(tmp_path: Path) -> None:
    """The check itself can fail: a figure that does not decode and a throwing script are both seen."""
    browser = _browser()
    page, figures = _page(tmp_path)
    text = page.read_text()
    broken = text.replace("data:image/png;base64,", "data:image/png;base64,AAAA", 1)
    broken = broken.replace("</main>", "<script>console.error('planted');nothere();</script></main>")
    bad = tmp_path / "broken.html"
    bad.write_text(broken)
    done = _run(browser, "--dump-dom", bad.as_uri())
    body = re.search(r"<body[^>]*>", done.stdout)
    assert body is not None
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(0)))
    assert attrs.get("figures-rendered") == str(figures - 1)
    assert "nothere" in attrs.get("errors", "")
    assert any(":CONSOLE" in line and "planted" in line for line in done.stderr.splitlines())
