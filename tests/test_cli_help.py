"""Every command-line entry point of the project prints its docstring's whole summary paragraph under `--help`
(built by `lerobot_mobilevla.cli.docstring_parser`) and exits 0: the real modules and scripts, run as
`__main__` in this process (`runpy`), so the heavy imports are paid once."""

from __future__ import annotations

import ast
import runpy
import sys
from pathlib import Path

import pytest

from lerobot_mobilevla.cli import docstring_parser

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__main__")
                 for package in ("lerobot_mobilevla", "dataset_converters") for p in (ROOT / package).rglob("*.py")
                 if "docstring_parser(__doc__" in p.read_text())  # every module CLI, found as the scripts are
SCRIPTS = ["train.py", "eval.py", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "scripts").glob("*.py")
                                          if "docstring_parser" in p.read_text()),
           *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "benchmarks").glob("bench_*.py"))]


def words(text: str) -> str:
    return " ".join(text.split())


def test_the_summary_is_the_whole_first_paragraph_and_the_rest_is_the_epilog_as_written():
    doc = """First line of the summary,
    its second line.

        python -m some.module --flag    # indented usage kept

    Details.
    """
    parser = docstring_parser(doc, prog="tool")
    assert parser.description == "First line of the summary,\n    its second line."
    assert parser.epilog.startswith("        python -m some.module --flag") and parser.epilog.endswith("Details.")
    help_text = parser.format_help()
    assert "its second line." in help_text and "        python -m some.module" in help_text
    assert docstring_parser("One line.").epilog is None and docstring_parser(None).description == ""


def run_help(run, target: str, capsys, monkeypatch) -> str:
    monkeypatch.setattr(sys, "argv", [target, "--help"])
    with pytest.raises(SystemExit) as done:
        run()
    assert done.value.code in (0, None), f"{target} --help exited {done.value.code}"
    return capsys.readouterr().out


def summary_of(doc: str) -> str:
    return words(doc.strip().partition("\n\n")[0])


@pytest.mark.parametrize("module", MODULES)
def test_module_help_prints_the_whole_summary(module, capsys, monkeypatch):
    import importlib.util

    spec = importlib.util.find_spec(module)
    origin = Path(spec.origin) if spec.submodule_search_locations is None else Path(spec.origin).with_name("__main__.py")
    doc = ast.get_docstring(ast.parse(origin.read_text()), clean=False)
    out = run_help(lambda: runpy.run_module(module, run_name="__main__", alter_sys=True), module, capsys, monkeypatch)
    assert summary_of(doc) in words(out), out[:2000]


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_help_prints_the_whole_summary(script, capsys, monkeypatch):
    path = ROOT / script
    doc = ast.get_docstring(ast.parse(path.read_text()), clean=False)
    monkeypatch.syspath_prepend(str(path.parent))
    out = run_help(lambda: runpy.run_path(str(path), run_name="__main__"), script, capsys, monkeypatch)
    assert summary_of(doc) in words(out), out[:2000]
