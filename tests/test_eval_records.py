"""scripts/eval_records.py on the repository's real record archives: extract -> pack gives the committed tar
stream again (deterministic packing), extract of the re-packed archive gives the same files, `list` names the
folders, the refusals name what is wrong, and every record path the docs' commands use is in an archive."""

import gzip
import itertools
import re
from pathlib import Path

from cli_env import load_script, refusal

ROOT = Path(__file__).resolve().parents[1]
records = load_script(ROOT / "scripts" / "eval_records.py", "eval_records_script")
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "docs" / "eval_records" / "README.md"]


def tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_extract_then_pack_gives_the_committed_archive_and_its_files_back(tmp_path, capsys):
    first = tmp_path / "first"
    records.main(["extract", "eval_stop_sft", "--to", str(first)])
    folders = capsys.readouterr().out.split()
    assert [Path(f).name for f in folders] == [f"eval_stop_sft_s{k}0000" for k in (1, 2, 3)]
    for folder in map(Path, folders):  # what pool_eval.py reads: the table and each task's run record
        assert (folder / "results.csv").read_text().startswith("policy,table,metric,value,episodes")
        assert len(list(folder.glob("runs/*/*/episodes.jsonl"))) == 6 == len(list(folder.glob("runs/*/*/run.json")))

    packed = tmp_path / "records"
    records.main(["--records", str(packed), "pack", "eval_stop_sft", *folders])
    repacked, committed = ((d / "eval_stop_sft.tar.gz").read_bytes() for d in (packed, records.RECORDS))
    assert gzip.decompress(repacked) == gzip.decompress(committed)  # the same tar stream (gzip's bytes follow zlib)
    assert repacked[3:8] == b"\0\0\0\0\0"  # gzip header: no file name flag, mtime 0
    capsys.readouterr()
    records.main(["--records", str(packed), "list"])
    assert capsys.readouterr().out.strip() == "eval_stop_sft: " + " ".join(Path(f).name for f in folders)
    records.main(["--records", str(packed), "list", "eval_stop_sft"])
    listed = capsys.readouterr().out.split()
    assert listed == sorted(listed) and "eval_stop_sft_s10000/results.csv" in listed

    second = tmp_path / "second"
    records.extract("eval_stop_sft", second, packed)
    assert tree(second) == tree(first) and len(tree(first)) == len(listed)


def test_refusals_name_the_archive_or_folder(tmp_path, capsys):
    source = tmp_path / "eval_x_s10000"
    source.mkdir()
    (source / "results.csv").write_text("policy,table,metric,value,episodes\n")
    (source / "video.mp4").write_bytes(b"\0")
    args = ["--records", str(tmp_path / "records")]
    records.main([*args, "pack", "eval_x", str(source)])
    assert records.members("eval_x", tmp_path / "records") == ["eval_x_s10000/results.csv"]  # no video
    assert "exists" in refusal(records.main, [*args, "pack", "eval_x", str(source)], capsys)
    assert "have: eval_x" in refusal(records.main, [*args, "extract", "eval_y"], capsys)
    missing = str(tmp_path / "no")
    assert "expected an eval.py output folder" in refusal(records.main, [*args, "pack", "z", missing], capsys)
    assert "record name" in refusal(records.main, [*args, "pack", "../z", str(source)], capsys)


def expand(path: str) -> list[str]:
    """Shell brace expansion of `a{1,2}b{x,y}` (no nesting)."""
    parts = re.split(r"\{([^{}]*)\}", path)
    choices = [[p] if i % 2 == 0 else p.split(",") for i, p in enumerate(parts)]
    return ["".join(c) for c in itertools.product(*choices)]


def test_every_record_the_docs_name_is_in_an_archive():
    members = {m for name in records.names() for m in records.members(name)}
    folders = {m.split("/", 1)[0] for m in members}
    text = "\n".join(p.read_text() for p in DOCS if p.exists())
    extracted = {name for line in re.findall(r"eval_records\.py extract ([^\n`]*)", text)
                 for name in itertools.takewhile(records.NAME.fullmatch, line.split())}
    assert extracted and extracted <= set(records.names()), extracted - set(records.names())
    paths = re.findall(r"outputs/eval_records/([A-Za-z0-9_{},*.\-/]+)", text)
    assert paths
    for path in (p.rstrip("/") for raw in paths for p in expand(raw.rstrip(".,"))):
        pattern = re.compile(re.escape(path).replace(r"\*", "[^/]*") + "(/.*)?")
        assert any(pattern.fullmatch(m) for m in members | folders), f"outputs/eval_records/{path}: in no archive"
    pointers = re.findall(r"docs/eval_records/([^\s`)'\"]*)", text)  # the folder itself, an archive or its README
    assert all(p in ("", "README.md") or p.removesuffix(".tar.gz") in records.names() for p in pointers), pointers
    described = set(re.findall(r"^- `([^`]+)`", (records.RECORDS / "README.md").read_text(), re.M))
    described |= set(re.findall(r", `([^`]+)`", (records.RECORDS / "README.md").read_text()))
    assert set(records.names()) <= described, set(records.names()) - described
