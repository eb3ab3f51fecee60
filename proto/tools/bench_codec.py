"""Time encode/decode of the hot messages: a (1, 64, 7) TrajectoryReply and a RobotState.

    python proto/tools/bench_codec.py [--number 20000]

Prints the best of 5 repeats in µs per call (construction is part of decode,
as in a service).  Never used at runtime.
"""

from __future__ import annotations

import argparse
import platform
import timeit

import numpy as np

from curvvae_proto import LatentCommand, RobotState, TrajectoryReply, TrajectoryRequest


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--number", type=int, default=20000)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    reply = TrajectoryReply(model="curvvae", t_s=np.linspace(0.0, 6.4, 64), poses=rng.normal(size=(1, 64, 7)),
                            pose_names=("x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"), flags=[[]],
                            latent_mahalanobis=[1.5], request_id="req-1")
    request = TrajectoryRequest(latents=rng.normal(size=(1, 3)), model="curvvae", request_id="req-1")
    state = RobotState(q_rad=rng.normal(size=7), dq_rad_s=rng.normal(size=7), tau_nm=rng.normal(size=7),
                       tip_position_m=[0.5, 0.0, 0.25], tip_quat_wxyz=[1.0, 0.0, 0.0, 0.0], contacts=[],
                       stamp_s=12.5, seq=1000)
    latent = LatentCommand(latent=[0.0, -1.2, 0.1])
    print(f"{platform.processor() or platform.machine()}, python {platform.python_version()}, numpy {np.__version__}")
    for msg in (reply, request, state, latent):
        data = msg.encode()
        cls = type(msg)
        enc = min(timeit.repeat(msg.encode, number=args.number, repeat=5)) / args.number * 1e6
        dec = min(timeit.repeat(lambda: cls.decode(data), number=args.number, repeat=5)) / args.number * 1e6
        print(f"{cls.__name__:18s} {len(data):5d} B  encode {enc:6.1f} µs  decode {dec:6.1f} µs  "
              f"round trip {enc + dec:6.1f} µs")


if __name__ == "__main__":
    main()
