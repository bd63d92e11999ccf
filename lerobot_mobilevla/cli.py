"""Command-line help from a module's docstring: the one place that says how every CLI of the project turns
its docstring into `--help`."""

from __future__ import annotations

import argparse


def docstring_parser(doc: str | None, **kwargs) -> argparse.ArgumentParser:
    """An `ArgumentParser` whose description is `doc`'s first paragraph (the summary, whole, however many lines
    it spans) and whose epilog is the rest (usage, details), both printed as written; `kwargs` go to
    `ArgumentParser` (`prog=`, ...)."""
    summary, _, details = (doc or "").strip().partition("\n\n")
    return argparse.ArgumentParser(description=summary, epilog=details.strip("\n").rstrip() or None,
                                   formatter_class=argparse.RawDescriptionHelpFormatter, **kwargs)
