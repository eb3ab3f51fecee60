"""The recorder core without Zenoh: which file a message goes to, what an execution file holds, the budget."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from curvvae_proto.messages import ModelInfo, RobotState
from mcap.reader import make_reader

from services.recorder.core import EXECUTION_METADATA, Recorder, RecorderConfig, RecorderError

from .helpers import Clock, execution


def _recorder(tmp_path: Path, clock: Clock, events: list, ended: list, **cfg) -> Recorder:
    config = RecorderConfig(directory=tmp_path, hold_s=1.0, **cfg)
    return Recorder(config, event=lambda *a: events.append(a), on_hold_end=ended.append, wall_ns=clock.wall_ns,
                    mono_s=clock.mono_s)


def _read(path: Path):
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(c.topic, m) for _, c, m in r.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return summary, msgs, meta


@pytest.mark.parametrize("trajectory_first", [False, True])
def test_one_execution_one_file_with_the_hold_and_the_rest_rolling(tmp_path, trajectory_first):
    clock, events, ended = Clock(), [], []
    rec = _recorder(tmp_path, clock, events, ended)
    # a state before the command goes to the rolling file
    from .helpers import state
    rec.handle("robot/state", state(0, clock.mono).encode(), None, clock.wall_ns(), clock.mono_s())
    sent = execution(rec.handle, clock, "c1", states=600, trajectory_first=trajectory_first)
    assert rec.execution is not None and rec.execution.outcome == "done"
    clock.advance(0.5)
    rec.tick(clock.mono)
    assert not ended, "the file stays open for the hold"
    clock.advance(0.6)
    rec.tick(clock.mono)
    assert len(ended) == 1
    ex = ended[0]
    info = ModelInfo(model="curvvae", info={"family": "curvvae", "weights_sha256": "ab" * 32, "library_version": "0.1.0"})
    rec.add_queried(ex, "model/info", info.encode())
    rec.finish(ex)
    assert rec.execution is None
    written = [e for e in events if e[1] == "recording_written"]
    assert len(written) == 1 and written[0][3]["command_id"] == "c1" and written[0][3]["outcome"] == "done"
    rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert [("rolling" in p.name) for p in files].count(False) == 1
    exe = next(p for p in files if "c1" in p.name)
    summary, msgs, meta = _read(exe)
    topics = {t for t, _ in msgs}
    assert {"/fork/latent", "/events/planner", "/controller/trajectory", "/robot/state", "/robot/effort",
            "/controller/state", "/model/info", "/tf", "/scene", "/robot_description"} <= topics
    counts = {t: sum(1 for x, _ in msgs if x == t) for t in topics}
    assert counts["/robot/state"] == len(sent["robot/state"]) == 600
    assert counts["/controller/state"] == len(sent["controller/state"])
    # every message decodes back to the message received, whose encoding is the bytes received
    got = [RobotState.from_dict(json.loads(m.data)) for t, m in msgs if t == "/robot/state"]
    assert all(a == b and a.encode() == b.encode() for a, b in zip(got, sent["robot/state"]))
    m = meta[EXECUTION_METADATA]
    assert m["outcome"] == "done" and m["command_id"] == "c1" and m["weights_sha256"] == "ab" * 32
    assert m["family"] == "curvvae" and m["artifact_version"] == "0.1.0"
    assert json.loads(m["command"])["latent"] == [0.1, -0.2, 0.3]
    assert float(m["tracking_rms_rad"]) == pytest.approx(1e-3)
    figures = json.loads(m["figures"])
    assert set(figures) == {"planned_s", "rms_mm", "max_mm", "rms_deg", "max_deg", "final_mm", "final_deg"}
    assert figures["planned_s"] == pytest.approx(2.5)
    streams = {k: json.loads(v) for k, v in meta["streams"].items()}
    assert streams["/robot/state"]["seq_gaps"] == 0 and streams["/robot/state"]["messages"] == 600
    # the rolling file has the state from before the command
    rolling = [p for p in files if "rolling" in p.name]
    _, rmsgs, _ = _read(rolling[0])
    assert [t for t, _ in rmsgs].count("/robot/state") == 1
    assert summary.statistics.message_count == len(msgs)


def test_a_refused_command_closes_its_file_at_once(tmp_path):
    clock, events, ended = Clock(), [], []
    rec = _recorder(tmp_path, clock, events, ended)
    execution(rec.handle, clock, "c2", refuse=True)
    rec.tick(clock.mono)
    assert rec.execution is None and not ended  # nothing to ask after a refusal
    rec.close()
    exe = next(p for p in tmp_path.glob("*.mcap") if "c2" in p.name)
    _, _, meta = _read(exe)
    assert meta[EXECUTION_METADATA]["outcome"] == "refused"
    assert "busy" in meta[EXECUTION_METADATA]["reason"]


def test_a_gap_in_a_stream_is_counted(tmp_path):
    clock, events, ended = Clock(), [], []
    rec = _recorder(tmp_path, clock, events, ended)
    execution(rec.handle, clock, "c3", states=300, gap_at=100)
    assert rec.stats["seq_gaps"] == 2  # one robot state and one effort
    rec.close()
    exe = next(p for p in tmp_path.glob("*.mcap") if "c3" in p.name)
    _, _, meta = _read(exe)
    assert json.loads(meta["streams"]["/robot/state"])["seq_gaps"] == 1
    assert meta[EXECUTION_METADATA]["outcome"] == "done"  # the motion had ended when the recorder stopped


def test_excluded_topics_are_left_out(tmp_path):
    clock, events, ended = Clock(), [], []
    rec = _recorder(tmp_path, clock, events, ended, exclude=("/robot/effort",))
    execution(rec.handle, clock, "c4", states=100)
    rec.close()
    exe = next(p for p in tmp_path.glob("*.mcap") if "c4" in p.name)
    _, msgs, _ = _read(exe)
    assert "/robot/effort" not in {t for t, _ in msgs} and "/robot/state" in {t for t, _ in msgs}


def test_the_disk_budget_removes_the_oldest_files_and_says_so(tmp_path):
    old = []
    for i in range(5):
        p = tmp_path / f"2020010{i}T000000.00Z_old.mcap"
        p.write_bytes(b"x" * 400_000)
        old.append(p)
    clock, events, ended = Clock(), [], []
    rec = _recorder(tmp_path, clock, events, ended, disk_budget_bytes=1_000_000)
    rec.enforce_budget()
    left = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert [p.name for p in old[:3]] == [n for n in [p.name for p in old] if n not in left]
    assert all(p.exists() for p in old[3:])
    (level, code, message, details), = events
    assert level == "warning" and code == "recordings_rotated" and details["removed"] == [p.name for p in old[:3]]
    assert "disk budget" in message
    rec.close()


def test_an_unwritable_folder_is_a_clear_error(tmp_path):
    # a folder below a plain file can be made by nobody, root included
    (tmp_path / "file").write_text("")
    with pytest.raises(RecorderError, match=r"recorder.directory '.*file/recordings' is not writable: .*--directory"):
        Recorder(RecorderConfig(directory=tmp_path / "file" / "recordings"))


def test_a_command_during_the_hold_ends_it_and_starts_its_own_file(tmp_path):
    clock, events, ended = Clock(), [], []
    rec = _recorder(tmp_path, clock, events, ended)
    execution(rec.handle, clock, "first", states=300)
    clock.advance(0.3)  # within the hold
    execution(rec.handle, clock, "second", states=300)
    assert [e.command_id for e in ended] == ["first"]  # its hold ended with the second command
    info = ModelInfo(model="curvvae", info={"family": "curvvae", "weights_sha256": "cd" * 32})
    rec.add_queried(ended[0], "model/info", info.encode())  # the reply comes while the second one runs
    rec.finish(ended[0])
    rec.close()
    for cid in ("first", "second"):
        path, = tmp_path.glob(f"*_{cid}.mcap")
        _, msgs, meta = _read(path)
        topics = [t for t, _ in msgs]
        assert topics.count("/fork/latent") == 1 and topics.count("/controller/trajectory") == 1, cid
        assert meta[EXECUTION_METADATA]["command_id"] == cid and meta[EXECUTION_METADATA]["outcome"] == "done"
        assert (topics.count("/model/info") == 1) == (cid == "first")
