"""What each command imports: no command loads torch, matplotlib, ray, transformers or polars before it
needs them, and --help / --version load no data library at all (start-up time; benchmarks/bench_latency.py).

Every command runs in a fresh interpreter through the console script's own entry (``tsfreq.cli:run``);
an ``atexit`` hook reports which of the watched modules were imported. The listing is printed
(``pytest -s`` shows it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

WATCHED = ("torch", "matplotlib", "ray", "transformers", "polars", "pandas", "pyarrow", "duckdb", "numpy",
           "pydantic")
NEVER_BEFORE_NEEDED = {"torch", "matplotlib", "ray", "transformers", "polars"}
NO_DATA = NEVER_BEFORE_NEEDED | {"pandas", "pyarrow", "duckdb", "numpy", "pydantic"}

_CHILD = (
    "import atexit, json, sys\n"
    f"WATCHED = {WATCHED!r}\n"
    "atexit.register(lambda: sys.stderr.write('IMPORTED ' + json.dumps([m for m in WATCHED if m in sys.modules])"
    " + '\\n'))\n"
    "sys.argv = ['tsfreq', *sys.argv[1:]]\n"
    "from tsfreq.cli import run\n"
    "run()\n"
)


def imported(*args: str, cwd: Path | None = None) -> tuple[int, set[str]]:
    done = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True, timeout=300,
                          cwd=cwd)
    lines = [line for line in done.stderr.splitlines() if line.startswith("IMPORTED ")]
    assert lines, done.stderr[-3000:]
    return done.returncode, set(json.loads(lines[-1].removeprefix("IMPORTED ")))


@pytest.fixture(scope="module")
def out(pave_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tsfreq.manifests.builder import BuildOptions, build_manifests

    folder = tmp_path_factory.mktemp("imports") / "out"
    build_manifests(BuildOptions("pave", [2.0, 10.0], folder, root=pave_root, models=["e2edriver"]))
    return folder


HELP_COMMANDS = ("index", "build-manifest", "verify", "sample-data", "golden", "contracts", "stats", "query",
                 "plan-iterations", "plot", "release", "sweep", "report", "toy", "models", "export", "codebook")


@pytest.mark.parametrize("args", [["--version"], ["--help"], ["version"],
                                  *([name, "--help"] for name in HELP_COMMANDS)],
                         ids=lambda a: " ".join(a))
def test_help_and_version_import_no_data_library(args: list[str]) -> None:
    code, modules = imported(*args)
    print(f"tsfreq {' '.join(args)}: {sorted(modules) or 'none of the watched modules'}")
    assert code == 0
    assert not modules & NO_DATA, sorted(modules)


def test_query_imports_duckdb_and_arrow_only(out: Path) -> None:
    code, modules = imported("query", str(out), "select 1")
    print(f"tsfreq query OUT 'select 1': {sorted(modules)}")
    assert code == 0
    assert {"duckdb", "pyarrow"} <= modules
    # pydantic is needed: query reads release.json and the sidecars through their typed records
    assert not modules & (NEVER_BEFORE_NEEDED | {"pandas"}), sorted(modules)


@pytest.mark.parametrize("args", [["stats", "{out}"], ["verify", "{out}"], ["contracts"],
                                  ["plan-iterations", "{out}", "--reference-hz", "10", "--epochs", "2",
                                   "--batch-size", "8"]],
                         ids=lambda a: a[0])
def test_reading_commands_import_none_of_the_heavy_libraries(out: Path, args: list[str]) -> None:
    code, modules = imported(*(a.format(out=out) for a in args))
    print(f"tsfreq {args[0]}: {sorted(modules)}")
    assert code == 0
    assert not modules & (NEVER_BEFORE_NEEDED | {"pandas"}), sorted(modules)


def test_the_lazy_module_imports_on_first_attribute() -> None:
    code = ("import sys\nfrom tsfreq.lazy import lazy_module\nm = lazy_module('fractions')\n"
            "assert 'fractions' not in sys.modules, 'too early'\nprint(m.Fraction(1, 3) + 1, 'fractions' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["4/3", "True"]


@pytest.mark.parametrize(("annotation", "values"), [
    (str, ["abc", "", "ünï", "--x"]),
    (int, ["0", "12", "-7", "012", 5, "1.5", "x", " 3", "+4", "1_000"]),
    (float, ["1", "1.5", "-0.25", ".5", "1e3", "2E-2", 3, 2.5, "nan", "inf", "x", "1_0.0"]),
    (bool, [True, False, "yes", "0"]),
    (Path, ["a/b", ".", "/nonexistent/x", Path("c")]),
    (list[str], [["a", "b"], ("c",)]),
    (list[Path], [["x", "y/z"], ()]),
])
def test_plain_values_convert_exactly_as_typer_converts_them(annotation: object, values: list[object]) -> None:
    """tsfreq.commands.typer_tweaks converts plain values itself (no pydantic); every result and every error
    equals typer's own converter's."""
    import typer.cli  # noqa: F401  (typer's internals loaded as a command would)
    from typer._coercion import resolve_type_descriptor
    from typer.models import OptionInfo

    import tsfreq.cli  # noqa: F401  (installs the converter)
    from tsfreq.commands import typer_tweaks as coercion

    assert coercion._original is not None
    from typer import core

    descriptor = resolve_type_descriptor(annotation, OptionInfo())
    ours, theirs = core.build_runtime_param(descriptor), coercion._original(descriptor)
    assert type(ours).__name__ == "LazyRuntimeParam"
    for value in values:
        outcomes = []
        for converter in (ours, theirs):
            try:
                outcomes.append(("ok", converter._coerce_value(value, param=None, ctx=None)))
            except Exception as exc:  # the same error, word for word
                outcomes.append(("error", type(exc).__name__, str(exc)))
        assert repr(outcomes[0]) == repr(outcomes[1]), (annotation, value, outcomes)
        if outcomes[0][0] == "ok":
            assert type(outcomes[0][1]) is type(outcomes[1][1]), (annotation, value)


def test_help_shows_list_parameters_by_their_element_type() -> None:
    """``codebook build --help`` showed ``manifests... <list[Path]>``; a list is shown as its element type."""
    from typer.testing import CliRunner

    from tsfreq.cli import app

    runner = CliRunner()
    shown = runner.invoke(app, ["codebook", "build", "--help"], env={"COLUMNS": "120"}, color=False)
    assert shown.exit_code == 0
    assert "manifests..." in shown.output and "<path>" in shown.output
    for args in (["codebook", "build"], ["codebook", "eval"], ["toy"], ["index"], ["build-manifest"], ["export"]):
        result = runner.invoke(app, [*args, "--help"], env={"COLUMNS": "120"}, color=False)
        assert result.exit_code == 0, args
        assert "list[" not in result.output, (args, result.output)
