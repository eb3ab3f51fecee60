"""The recorder: nothing lost, little CPU, no harm to the controller, and recordings that replay.

    python bench/recorder.py [--minutes 10] [--every-s 20] [--replays 10] [--out runs/bench-recorder]

Starts a private stack as `curvvae up` does (model server, sim robot, rt controller, planner and the
recorder; free ports). For the first half of the minutes the recorder runs; for the second half it is stopped; in both
an execution (the CurvVAE's stored tilt latents in turn) starts every `--every-s` seconds, so the
controller's figures of the two halves come from the same run. Then up to `--replays` of the recorded
executions are replayed (`curvvae replay`) and compared with their recordings.

Last line, JSON:
- messages_lost: sequence numbers missing from every stream (robot state and effort, controller state,
  trajectories, each service's events) over all the recorder's files, between each stream's first and last;
- recorder_cpu_share: the recorder's CPU time over its wall time while it ran (share of one core);
- periods_over_4ms_on / _off: the controller's loop periods longer than 4 ms in each half, and
  period_deviation_p99_us_on / _off: the 99th percentile of |period - 2 ms| (from its histogram);
- bytes_per_s: bytes of the execution files per second of execution (compression on);
- replay_waypoints_identical, replay_plan_max_diff (the learned fork-tip targets, m), replay_tip_rms_diff_mm:
  the worst of the replays; replay_plan_timing_max_diff_s: the learned part's timing, reported.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from curvvae import artifact
from curvvae.latent_search import stored_tilt_latents
from services.model_server.config import DEFAULT_MODELS_DIR
from services.recorder.recordings import TIP_TOLERANCE_MM, read, replay
from services.system.send import Execution, controller_holds, latent_text, planner_subscribed, put_latent
from services.system.stack import METRICS_BASE_PORT, Stack, free_offset

REPO = Path(__file__).resolve().parents[1]
PERIOD_S = 0.002


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _histogram(url: str) -> tuple[np.ndarray, np.ndarray]:
    """The controller's loop-period histogram: bucket upper edges (s) and cumulative counts."""
    text = urllib.request.urlopen(url, timeout=10).read().decode()
    edges, counts = [], []
    for line in text.splitlines():
        if line.startswith("curvvae_rt_controller_loop_period_seconds_bucket"):
            le = line.split('le="', 1)[1].split('"', 1)[0]
            edges.append(float("inf") if le == "+Inf" else float(le))
            counts.append(float(line.rsplit(" ", 1)[1]))
    return np.array(edges), np.array(counts)


def _period_figures(before, after) -> tuple[int, float]:
    edges, c = after[0], after[1] - before[1]
    total = c[-1]
    over_4ms = int(total - c[np.searchsorted(edges, 0.004)])
    per = np.diff(np.concatenate([[0.0], c]))
    # |period - 2 ms| per bucket, taken at the bucket's edge farther from 2 ms (an upper bound)
    lower = np.concatenate([[0.0], edges[:-1]])
    dev = np.maximum(np.abs(np.where(np.isinf(edges), lower * 2, edges) - PERIOD_S), np.abs(lower - PERIOD_S))
    order = np.argsort(dev)
    cum = np.cumsum(per[order])
    p99 = float(dev[order][np.searchsorted(cum, 0.99 * total)]) if total else float("nan")
    return over_4ms, p99 * 1e6


def _executions(session, st: Stack, latents: list, seconds: float, every_s: float, tag: str) -> list[dict]:
    out, i = [], 0
    t_end = time.monotonic() + seconds
    while time.monotonic() + every_s * 0.5 < t_end:
        slot = time.monotonic()
        cid = f"bench-{tag}-{i}"
        if not controller_holds(session, 60.0, st.keys):
            raise SystemExit("the controller does not hold within 60 s")
        with Execution(session, cid, st.keys) as ex:
            planner_subscribed(session, 5.0, st.keys)
            ex.mark_sent()
            put_latent(session, latent_text(latents[i % len(latents)], command_id=cid), st.keys)
            r = ex.wait(90.0)
        out.append({"command_id": cid, "ok": r.ok, "message": r.message})
        print(f"  {cid}: {'done' if r.ok else 'FAILED: ' + r.message}", flush=True)
        i += 1
        time.sleep(max(0.0, slot + every_s - time.monotonic()))
    return out


def _lost(directory: Path) -> tuple[int, dict]:
    seqs: dict[str, set] = {}
    for p in directory.glob("*.mcap"):
        with open(p, "rb") as f:
            for _, ch, m in make_reader(f).iter_messages():
                if ch.topic.startswith(("/robot/", "/controller/", "/events/")):
                    seq = json.loads(m.data).get("seq")
                    if seq is not None:
                        seqs.setdefault(ch.topic, set()).add(seq)
    per = {t: (max(s) - min(s) + 1 - len(s)) for t, s in seqs.items()}
    return sum(per.values()), per


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--every-s", type=float, default=20.0)
    ap.add_argument("--replays", type=int, default=10)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or REPO / "runs" / f"bench-recorder-{time.strftime('%Y%m%d-%H%M%S')}"
    rec_dir = out / "recordings"
    rec_dir.mkdir(parents=True, exist_ok=True)
    table = stored_tilt_latents(artifact.load(DEFAULT_MODELS_DIR / "curvvae"))
    latents = [table[t].tolist() for t in sorted(table)]
    offset = free_offset()
    st = Stack(port_offset=offset, metrics_base_port=METRICS_BASE_PORT, log_dir=out / "logs", recordings_dir=rec_dir)
    half_s = args.minutes * 30.0
    result: dict = {"bench": "recorder", "minutes": args.minutes, "every_s": args.every_s}
    st.start()
    try:
        with st.session("bench") as session:
            st.wait_ready(session, 120)
            metrics = f"http://127.0.0.1:{st.metrics['rt_controller']}/metrics"
            rec = st.procs["recorder"]  # the stack's own, as `curvvae up` starts it
            print(f"recorder on for {half_s:.0f} s", flush=True)
            h0, w0, c0 = _histogram(metrics), time.monotonic(), _cpu_s(rec.pid)
            on = _executions(session, st, latents, half_s, args.every_s, "on")
            h1, w1, c1 = _histogram(metrics), time.monotonic(), _cpu_s(rec.pid)
            rec.send_signal(signal.SIGTERM)
            rec.wait(300)
            result["recorder_cpu_share"] = (c1 - c0) / (w1 - w0)
            print(f"recorder off for {half_s:.0f} s", flush=True)
            h2 = _histogram(metrics)
            off = _executions(session, st, latents, half_s, args.every_s, "off")
            h3 = _histogram(metrics)
            result["periods_over_4ms_on"], result["period_deviation_p99_us_on"] = _period_figures(h0, h1)
            result["periods_over_4ms_off"], result["period_deviation_p99_us_off"] = _period_figures(h2, h3)
            result["executions_on"], result["executions_off"] = len(on), len(off)
            result["failed"] = [e for e in on + off if not e["ok"]]
            result["messages_lost"], result["lost_per_stream"] = _lost(rec_dir)
            files = [read(p) for p in sorted(rec_dir.glob("*_bench-on-*.mcap"))]
            size = sum(r.path.stat().st_size for r in files)
            span = sum((max(t for v in r.messages.values() for t, _ in v) - min(t for v in r.messages.values()
                                                                                for t, _ in v)) * 1e-9 for r in files)
            result["bytes_per_s"] = size / span if span else float("nan")
            done = [r for r in files if r.execution.get("outcome") == "done"][:args.replays]
            replays = []
            for r in done:
                got = replay(r.path, session, st.keys, 90.0, TIP_TOLERANCE_MM)
                replays.append(got)
                print(f"  replay {r.path.name}: waypoints identical {got.get('waypoints_identical')}, plan "
                      f"{got.get('plan_max_diff')}, tip RMS {got.get('tip_rms_diff_mm')} mm", flush=True)
            ok = [x for x in replays if "waypoints_identical" in x]
            result["replays"] = len(replays)
            result["replay_waypoints_identical"] = bool(ok) and all(x["waypoints_identical"] for x in ok)
            result["replay_plan_max_diff"] = max((x["plan_max_diff"] for x in ok if x["plan_max_diff"] is not None),
                                                 default=None)
            result["replay_plan_timing_max_diff_s"] = max((x["plan_timing_max_diff_s"] for x in ok
                                                           if x["plan_timing_max_diff_s"] is not None), default=None)
            result["replay_tip_rms_diff_mm"] = max((x["tip_rms_diff_mm"] for x in ok
                                                    if x["tip_rms_diff_mm"] is not None), default=None)
    finally:
        st.stop()
    result["folder"] = str(out)
    print(json.dumps(result, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
