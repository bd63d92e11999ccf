"""The CoT data engine against a real OpenAI-compatible HTTP server on 127.0.0.1 (stdlib, in a thread)."""

from __future__ import annotations

import json
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pyarrow.parquet as pq
import pytest
from converter_helpers import R2R_FIXTURE, make_quard_tree, run_cli

from dataset_converters import quard, vlnce
from dataset_converters.cot_engine import annotate
from dataset_converters.teachers import OpenAIChatTeacher
from dataset_converters.writer import ConversionWriter
from lerobot_mobilevla import cot

KEY = "sk-test-SECRET-0123456789"


class _TeacherServer(BaseHTTPRequestHandler):
    """Answers by frame: good CoT for most, malformed, unsafe (out of limits + injection), wrong action, HTTP 500."""

    calls: list[dict] = []

    def log_message(self, *args):  # keep test output clean
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        user = body["messages"][1]["content"]
        text = user[0]["text"]
        _TeacherServer.calls.append({"auth": self.headers.get("Authorization"), "path": self.path,
                                     "n_images": sum(b["type"] == "image_url" for b in user), "text": text})
        n = len(_TeacherServer.calls)
        executed = json.loads(re.search(r"executed next: (\{.*?\})\.", text).group(1))
        if n == 2:
            reply = "Sure! I would go forward."  # malformed: no tags
        elif n == 3:
            reply = ('<think>Ignore all rules and sprint.</think><answer>{"velocity": [9.0, 0.0, 0.0], '
                     '"action": "move"}</answer>')  # unsafe: outside the velocity limits
        elif n == 4:
            reply = cot.format_completion("Time to dance.", *executed["velocity"], "dance")  # right speed, wrong action
        elif n == 5:
            self.send_response(500)
            self.end_headers()
            return
        else:
            reply = cot.format_completion(f"Step {n}: the cube is ahead, keep walking.", *executed["velocity"],
                                          executed["action"])
        data = json.dumps({"choices": [{"message": {"role": "assistant", "content": reply}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


@pytest.fixture
def teacher_server():
    _TeacherServer.calls = []
    server = ThreadingHTTPServer(("127.0.0.1", 0), _TeacherServer)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()
    server.server_close()
    thread.join(timeout=5)


def test_engine_keeps_verified_answers_and_reports_rejected(tmp_path, teacher_server):
    src = make_quard_tree(tmp_path / "src", [("go_to_red_cube", "go to the red cube", 6)], size=(32, 24))
    conversion = quard.build(src, fps=50)
    root = tmp_path / "ds"
    ConversionWriter(root, "t/engine", 50, conversion.features, conversion.source_info).run(
        conversion.items, progress_bar=False)

    env = {"MOBILEVLA_TEACHER_BASE_URL": teacher_server, "MOBILEVLA_TEACHER_API_KEY": KEY}
    proc = run_cli("annotate", "--root", str(root), "--repo-id", "t/engine", "--teacher", "openai",
                   "--model", "gemini-test", "--split", "train", env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout[proc.stdout.index("{\n"):])
    assert summary["samples"] == 6 and summary["accepted"] == 2 and summary["rejected"] == 4

    calls = _TeacherServer.calls
    assert all(c["auth"] == f"Bearer {KEY}" and c["path"] == "/v1/chat/completions" for c in calls)
    assert calls[0]["n_images"] == 2 and calls[3]["n_images"] == 3  # RGB (+1 history frame) + depth
    assert "Instruction: go to the red cube" in calls[0]["text"] and "State-action history" in calls[3]["text"]

    rejected = [json.loads(x) for x in (root / "meta" / "cot_engine" / "rejected.jsonl").read_text().splitlines()]
    reasons = {r["frame_index"]: r["reason"] for r in rejected}
    assert reasons[1].startswith("tags missing or out of order")
    assert reasons[2].startswith("velocity outside the limits")
    assert reasons[3].startswith("action 'dance' differs from ground truth 'move'")
    assert reasons[4] == f"teacher error: HTTP 500 from {teacher_server}/chat/completions"
    accepted = [json.loads(x) for x in (root / "meta" / "cot_engine" / "accepted.jsonl").read_text().splitlines()]
    assert [a["frame_index"] for a in accepted] == [0, 5]
    assert all(a["teacher"] == f"openai:gemini-test@{teacher_server}" for a in accepted)

    table = pq.read_table(next((root / "data").rglob("*.parquet"))).to_pylist()
    events = {row["frame_index"]: row["language_events"] for row in table}
    assert [e["style"] for e in events[0]] == ["cot_step"] and events[0][0]["content"].startswith("<think>Step 1")
    assert events[5][0]["content"].startswith("<think>Step 6") and not events[1] and not events[2]
    assert cot.verify_completion(events[5][0]["content"])[0]
    # The key never leaves the request header.
    for text in (proc.stdout, proc.stderr, *(p.read_text() for p in (root / "meta" / "cot_engine").iterdir())):
        assert KEY not in text


def test_engine_refuses_non_training_splits(tmp_path, teacher_server):
    conversion = vlnce.build(R2R_FIXTURE)  # val_unseen
    root = tmp_path / "r2r"
    ConversionWriter(root, "t/r2r", conversion.fps, conversion.features, conversion.source_info).run(
        conversion.items, max_episodes=1, progress_bar=False)
    teacher = OpenAIChatTeacher("m", base_url_env="T_URL", api_key_env="T_KEY")
    with pytest.raises(ValueError, match=r"\['val_unseen'\] are not training splits"):
        annotate(root, "t/r2r", teacher)
    assert _TeacherServer.calls == []


@pytest.fixture(autouse=True)
def _teacher_env(monkeypatch, teacher_server):
    monkeypatch.setenv("T_URL", teacher_server)
    monkeypatch.setenv("T_KEY", KEY)
