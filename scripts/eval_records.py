"""List, extract and pack the evaluation records of docs/EXPERIMENTS.md: one `<name>.tar.gz` per experiment in
docs/eval_records/, holding that experiment's `eval.py` output folders (one per seed set) without the videos.

    python scripts/eval_records.py list                              # every archive and its folders
    python scripts/eval_records.py list eval_stop_sft                # one archive's files
    python scripts/eval_records.py extract eval_stop_sft eval_d16    # -> outputs/eval_records/<folder>/...
    python scripts/eval_records.py extract eval_stop_sft --to DIR
    python scripts/eval_records.py pack eval_new outputs/eval_new_s10000 outputs/eval_new_s20000

`extract` writes each archive's folders under `--to` (default `outputs/eval_records`, which git ignores) and
prints them, so `scripts/pool_eval.py` pools them again on any checkout:

    python scripts/eval_records.py extract eval_stop_sft eval_d16
    python scripts/pool_eval.py --endings outputs/eval_records/eval_stop_sft_s{1,2,3}0000/results.csv \\
      outputs/eval_records/eval_d16_s2000_s{1,2,3}0000/results.csv

`pack NAME FOLDER...` writes docs/eval_records/NAME.tar.gz from the folders given (each kept under its own
name; regular files only) and refuses an archive that exists. It is deterministic: members sorted by path,
mtime 0, owner root, mode 644, a gzip header without file name or time, so the same folders give the same
tar stream (and, with one zlib, the same bytes). A folder's `results.csv` / `results.md` and
`runs/<policy>/<task>/{run.json,episodes.jsonl}` are what `pool_eval.py` reads; `*.mp4` files are left out.
"""

from __future__ import annotations

import gzip
import io
import re
import sys
import tarfile
from pathlib import Path

from lerobot_mobilevla.cli import docstring_parser

RECORDS = Path(__file__).resolve().parents[1] / "docs" / "eval_records"  # the archives' one home
DEFAULT_TO = Path("outputs/eval_records")
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
SKIPPED_SUFFIXES = (".mp4",)  # videos stay out of the repository


def archive_path(name: str, records: Path = RECORDS) -> Path:
    """The archive of one experiment; ValueError naming the name and what was expected."""
    if not NAME.fullmatch(name) or name.endswith(".tar.gz"):
        raise ValueError(f"record name {name!r}: expected letters, digits, '_', '.', '-' without '.tar.gz'")
    return records / f"{name}.tar.gz"


def names(records: Path = RECORDS) -> list[str]:
    """Every archive's name in `records`, sorted."""
    return sorted(p.name.removesuffix(".tar.gz") for p in records.glob("*.tar.gz"))


def open_archive(name: str, records: Path = RECORDS) -> tarfile.TarFile:
    """The archive opened for reading; FileNotFoundError naming it and the names there are."""
    path = archive_path(name, records)
    if not path.is_file():
        have = ", ".join(names(records)) or "none"
        raise FileNotFoundError(f"{path}: no such record archive (have: {have})")
    return tarfile.open(path, mode="r:gz")


def members(name: str, records: Path = RECORDS) -> list[str]:
    """The archive's file paths (`<folder>/<path inside it>`), in their stored (sorted) order."""
    with open_archive(name, records) as archive:
        return [m.name for m in archive.getmembers()]


def folders(name: str, records: Path = RECORDS) -> list[str]:
    """The `eval.py` output folders an archive holds, sorted."""
    return sorted({path.split("/", 1)[0] for path in members(name, records)})


def pack(name: str, sources: list[Path], records: Path = RECORDS) -> Path:
    """Write `records/<name>.tar.gz` from the folders `sources` (each under its own name); -> its path.
    Refuses (naming the path) an existing archive, a source that is not a folder, two sources of one name and
    anything in a source that is neither a folder nor a regular file."""
    path = archive_path(name, records)
    if path.exists():
        raise FileExistsError(f"{path}: exists; records are kept as packed (remove it first to re-pack)")
    files: list[tuple[str, Path]] = []
    for source in sources:
        if not source.is_dir():
            raise NotADirectoryError(f"{source}: expected an eval.py output folder")
        for file in source.rglob("*"):
            if file.is_symlink() or not (file.is_file() or file.is_dir()):
                raise ValueError(f"{file}: only regular files and folders can be packed")
            if file.is_file() and not file.name.endswith(SKIPPED_SUFFIXES):
                files.append((f"{source.name}/{file.relative_to(source).as_posix()}", file))
    if len({source.name for source in sources}) != len(sources):
        raise ValueError(f"{name}: two source folders share a name ({', '.join(str(s) for s in sources)})")
    if not files:
        raise ValueError(f"{name}: no files in {', '.join(str(s) for s in sources)}")
    records.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    with (gzip.GzipFile(filename="", mode="wb", fileobj=buffer, compresslevel=9, mtime=0) as zipped,
          tarfile.open(fileobj=zipped, mode="w", format=tarfile.PAX_FORMAT) as archive):
        for member, file in sorted(files):
            data = file.read_bytes()
            info = tarfile.TarInfo(member)
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = "root"
            archive.addfile(info, io.BytesIO(data))
    path.write_bytes(buffer.getvalue())
    return path


def extract(name: str, to: Path = DEFAULT_TO, records: Path = RECORDS) -> list[Path]:
    """Write the archive's folders under `to` (files already there are replaced); -> the folders.
    Only regular files inside `to` are written (tarfile's `data` filter refuses anything else, naming it)."""
    to.mkdir(parents=True, exist_ok=True)
    with open_archive(name, records) as archive:
        for member in archive.getmembers():
            if not member.isfile():
                raise ValueError(f"{archive_path(name, records)}: member {member.name!r} is not a file")
        archive.extractall(to, filter="data")
    return [to / folder for folder in folders(name, records)]


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--records", type=Path, default=RECORDS, help="the folder of the archives")
    commands = parser.add_subparsers(dest="command", required=True)
    show = commands.add_parser("list", help="every archive and its folders, or one archive's files")
    show.add_argument("name", nargs="?", help="one archive's name (without .tar.gz)")
    out = commands.add_parser("extract", help="write archives' folders under --to")
    out.add_argument("name", nargs="+", help="archive names (without .tar.gz)")
    out.add_argument("--to", type=Path, default=DEFAULT_TO, help=f"where to write (default {DEFAULT_TO})")
    make = commands.add_parser("pack", help="write NAME.tar.gz from eval.py output folders")
    make.add_argument("name", help="the archive's name (without .tar.gz)")
    make.add_argument("folders", nargs="+", type=Path, help="eval.py output folders, kept by name")
    args = parser.parse_args(argv)
    try:
        if args.command == "list" and args.name:
            print("\n".join(members(args.name, args.records)))
        elif args.command == "list":
            for name in names(args.records):
                print(f"{name}: {' '.join(folders(name, args.records))}")
        elif args.command == "extract":
            for name in args.name:
                for folder in extract(name, args.to, args.records):
                    print(folder)
        else:
            print(pack(args.name, args.folders, args.records))
    except (OSError, ValueError, tarfile.TarError) as error:
        sys.exit(f"eval_records.py {args.command}: {error}")


if __name__ == "__main__":
    main()
