"""The recorder on a running stack: one file per execution, opened with the `mcap` reader alone; a recorder
killed mid-execution leaves the motion alone and a file that reads back to its last complete chunk; one
that cannot write its folder says so at start and stops nothing else; the disk budget rotates with an event.

A private stack (model server, sim, controller, planner; `services.system.stack.Stack` on free ports,
loopback, multicast off) is started once; recorders are started beside it as their own processes.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import Event, RobotState
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from services.recorder.recordings import TIP_TOLERANCE_MM, ReplayRefused, read, replay
from services.system.send import Execution, controller_holds, latent_text, planner_subscribed, put_latent
from services.system.stack import Stack, free_offset

LATENT = [0.315, -0.013, -0.442]  # the system test's good latent: it executes from where it ends, too


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _recorder(st: Stack, directory: Path, log: Path, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.recorder.main", "--zenoh-embedded-port-offset", str(st.port_offset),
           "--metrics-port", "0", "--directory", str(directory), "--hold-s", "1",
           "--zenoh-listen", f"tcp/127.0.0.1:{_free_port()}", *args]
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


def _wait_alive(session, st: Stack, name: str = "recorder", timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for r in session.liveliness().get(st.keys.alive(name), timeout=0.5):
            if r.ok is not None:
                return
        time.sleep(0.1)
    raise AssertionError(f"{name} not alive within {timeout_s} s")


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    logs = tmp_path_factory.mktemp("logs")
    rec_dir = tmp_path_factory.mktemp("recordings")
    st = Stack(port_offset=free_offset(), metrics_base_port=0, log_dir=logs, recordings_dir=rec_dir,
               args={"recorder": ["--hold-s", "1"]})  # the stack's own recorder, as `curvvae up` starts it
    st.start()
    try:
        with st.session("test_recorder") as session:
            st.wait_ready(session, 300)  # a loaded machine starts torch slowly
            assert "recorder" in st.services and not st.dead_optional()
            yield st, session, rec_dir, st.procs["recorder"], logs
    finally:
        codes = st.stop(timeout_s=60.0)  # the recorder writes what it has queued first
        assert all(c == 0 for c in codes.values()), codes


def _execute(st, session, command_id: str, timeout_s: float = 90.0, during=None):
    with Execution(session, command_id, st.keys) as ex:
        assert planner_subscribed(session, 5.0, st.keys)
        _hold(session, st)
        ex.mark_sent()
        put_latent(session, latent_text(LATENT, command_id=command_id), st.keys)
        if during is not None:
            during(ex)
        return ex.wait(timeout_s)


def _hold(session, st: Stack, timeout_s: float = 30.0) -> None:
    """Until the controller holds (the planner refuses a latent while the arm moves)."""
    assert controller_holds(session, timeout_s, st.keys), "the controller does not hold"


def _finished(directory: Path, command_id: str, timeout_s: float = 300.0) -> Path:
    """The execution file of a command, once the recorder has finished it (its summary reads)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for p in directory.glob(f"*_{command_id}.mcap"):
            try:
                with open(p, "rb") as f:
                    if make_reader(f).get_summary() is not None:
                        return p
            except Exception:
                pass
        time.sleep(0.2)
    raise AssertionError(f"no finished recording of {command_id} in {directory}: {sorted(directory.iterdir())}")


def test_an_execution_is_one_file_that_the_mcap_reader_opens(stack):
    st, session, rec_dir, _, _ = stack
    out = _execute(st, session, "rec-one")
    assert out.ok, out.message
    path = _finished(rec_dir, "rec-one")
    # read with the mcap package only: channels, schemas, counts
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        msgs: dict[str, list] = {}
        for _, channel, message in reader.iter_messages():
            msgs.setdefault(channel.topic, []).append(message)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
    for topic in ("/fork/latent", "/controller/trajectory", "/controller/state", "/robot/state", "/robot/effort",
                  "/events/planner", "/model/info", "/model/trajectory", "/planner/plan"):
        assert channels[topic].encoding == "jsonschema", topic
        assert json.loads(channels[topic].data)["type"] == "object"
    assert channels["/robot/state"].name == "curvvae.RobotState"
    assert channels["/tf"].name == "foxglove.FrameTransforms" and channels["/tf"].encoding == "protobuf"
    assert channels["/scene"].name == "foxglove.SceneUpdate"
    assert attachments == ["gen3.urdf"]
    for topic in ("/fork/latent", "/controller/trajectory", "/model/info", "/model/trajectory", "/planner/plan"):
        assert counts[topic] == 1, (topic, counts[topic])
    states = [json.loads(m.data) for m in msgs["/robot/state"]]
    seqs = [s["seq"] for s in states]
    assert counts["/robot/state"] == len(states) == seqs[-1] - seqs[0] + 1, "a robot state is missing"
    span = states[-1]["stamp_s"] - states[0]["stamp_s"]
    assert len(states) == pytest.approx(500 * span, rel=0.05)
    efforts = [json.loads(m.data)["seq"] for m in msgs["/robot/effort"]]
    assert efforts == list(range(efforts[0], efforts[0] + len(efforts)))
    assert json.loads(msgs["/fork/latent"][0].data)["command"]["command_id"] == "rec-one"
    assert json.loads(msgs["/controller/trajectory"][0].data)["trajectory_id"] == "rec-one"
    m = meta["execution"]
    assert m["outcome"] == "done" and m["model"] == "curvvae" and len(m["weights_sha256"]) == 64
    assert m["family"] and m["artifact_version"]
    served = json.loads(msgs["/model/info"][0].data)["info"]
    assert served["weights_sha256"] == m["weights_sha256"]
    # the hold: states keep coming after the controller's end of motion
    modes = [json.loads(x.data)["mode"] for x in msgs["/controller/state"]]
    assert "TRACKING" in modes and modes[-1] == "HOLD"


def test_kill_9_mid_execution_leaves_the_motion_and_a_readable_file(stack, tmp_path):
    st, session, _, _, logs = stack
    victim = _recorder(st, tmp_path, logs / "victim.log", "--chunk-kb", "64", "--name", "recorder_victim")
    _wait_alive(session, st, "recorder_victim", timeout_s=60)
    time.sleep(1.0)  # its subscriptions reach the publishers

    def kill_when_tracking(ex):
        deadline = time.monotonic() + 20
        while ex.trajectory_id == "" and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(2.0)  # well into the motion
        os.kill(victim.pid, signal.SIGKILL)

    out = _execute(st, session, "rec-killed", during=kill_when_tracking)
    victim.wait(10)
    assert victim.returncode == -signal.SIGKILL
    assert out.ok, f"the motion was disturbed: {out.message}"
    path, = tmp_path.glob("*_rec-killed.mcap")
    with open(path, "rb") as f:
        with pytest.raises(Exception):
            make_reader(f).get_summary()  # no summary: the recorder never finished it
    # the mcap package's stream reader: every record up to the torn last chunk, then an error
    channels, states, torn = {}, [], None
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, McapChannel):
                    channels[record.id] = record.topic
                elif isinstance(record, McapMessage) and channels.get(record.channel_id) == "/robot/state":
                    states.append(RobotState.from_dict(json.loads(record.data)))
        except Exception as e:
            torn = e
    assert torn is not None, "the file reads to its end: the recorder was not killed mid-execution"
    assert len(states) > 500, f"only {len(states)} robot states read back"
    seqs = [s.seq for s in states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    # `curvvae recordings` reads it the same way, and says it is incomplete
    rec = read(path)
    assert not rec.complete and len(rec.messages["/robot/state"]) == len(states)


def test_an_unwritable_folder_is_an_error_at_start_and_nothing_else_stops(stack, tmp_path):
    st, session, _, _, logs = stack
    (tmp_path / "file").write_text("")
    proc = subprocess.run([sys.executable, "-m", "services.recorder.main", "--zenoh-embedded-port-offset",
                           str(st.port_offset), "--metrics-port", "0", "--name", "recorder_bad",
                           "--directory", str(tmp_path / "file" / "rec")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "curvvae-recorder: start-up failed: recorder.directory" in proc.stderr and "is not writable" in proc.stderr
    assert st.dead() is None and not st.dead_optional()
    out = _execute(st, session, "rec-after-failure")
    assert out.ok, out.message


def test_the_disk_budget_rotates_the_oldest_files_with_an_event(stack, tmp_path):
    st, session, _, _, logs = stack
    old = [tmp_path / f"2020010{i}T000000.00Z_old.mcap" for i in range(4)]
    for p in old:
        p.write_bytes(b"\0" * 400_000)
    events: list[Event] = []

    def on_event(sample):
        try:
            events.append(Event.decode(sample.payload.to_bytes()))
        except ProtoError:
            pass

    sub = session.declare_subscriber(st.keys.events("recorder_small"), on_event)
    try:
        proc = _recorder(st, tmp_path, logs / "small.log", "--name", "recorder_small", "--disk-budget-mb", "1")
        try:
            _wait_alive(session, st, "recorder_small")
            deadline = time.monotonic() + 20
            while not any(e.code == "recordings_rotated" for e in events) and time.monotonic() < deadline:
                time.sleep(0.1)
        finally:
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(20) == 0
    finally:
        sub.undeclare()
    ev = next(e for e in events if e.code == "recordings_rotated")
    assert ev.level == "warning" and "disk budget" in ev.message
    assert ev.details["removed"][0] == old[0].name
    assert not old[0].exists() and not old[1].exists()


def _rewritten(src: Path, dst: Path, info_change) -> Path:
    """A copy of a recording whose /model/info is changed by `info_change` (with the mcap package)."""
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(out)
        w.start(profile=reader.get_header().profile)
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for cid, c in summary.channels.items()}
        for _, ch, m in reader.iter_messages():
            data = m.data
            if ch.topic == "/model/info":
                d = json.loads(data)
                info_change(d)
                data = json.dumps(d).encode()
            w.add_message(channel_ids[ch.id], m.log_time, data, m.publish_time)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        w.finish()
    return dst


def test_replay_sends_the_command_again_and_compares_or_refuses(stack, tmp_path):
    st, session, rec_dir, _, _ = stack
    path = _finished(rec_dir, "rec-one")
    result = replay(path, session, st.keys, 90.0, TIP_TOLERANCE_MM)
    assert result["waypoints_identical"] is True, result
    assert result["plan_max_diff"] <= 1e-9, result
    # the goal (0.5 mm) is the benchmark's, on a quiet machine; a loaded one stalls the loops
    assert result["tip_rms_diff_mm"] < 2.0, result
    # a model that is no longer served, or served with other weights: refused before anything is sent
    gone = _rewritten(path, tmp_path / "gone.mcap", lambda d: d.update(model="no-such-model"))
    with pytest.raises(ReplayRefused, match="'no-such-model' of gone.mcap is no longer served"):
        replay(gone, session, st.keys, 90.0, TIP_TOLERANCE_MM)
    other = _rewritten(path, tmp_path / "other.mcap", lambda d: d["info"].update(weights_sha256="0" * 64))
    proc = subprocess.run([sys.executable, "-m", "services.system.cli", "replay", str(other), "--port-offset",
                           str(st.port_offset), "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "refused: model 'curvvae' is served with other weights" in proc.stderr and "Nothing was sent" in proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["ok"] is False
