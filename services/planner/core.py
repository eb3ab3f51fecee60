"""The planner's logic without Zenoh: learned fork-tip waypoints -> a checked, timed joint trajectory.

    poses (data frame) --place--> base frame --approach--> + path from the arm's pose
        --ik.solve_path--> joint waypoints --checks--> --timing.time_path--> Plan (+ report)

The learned motion lasts as long as requested (its waypoints' times t_s) where the joint limits allow
it, else as short as they allow; `fastest` asks for the latter outright. The approach is always as
fast as the limits allow (timing.py).

Every check that fails raises `PlanError` whose message names the waypoint,
the joint (where there is one), the value and the limit; nothing is sent to
the controller then. Never imports zenoh; never holds robot state of its own
(the caller passes the arm's current joint angles).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from curvvae.robot.gen3 import JOINT_NAMES, JointLimits
from curvvae.robot.kinematics import Kinematics

from .ik import IKConfig, IKResult, solve_path
from .placement import descent, place, transfer, unwrap
from .timing import RequestedTiming, TimedTrajectory, TimingConfig, TimingError, time_path


class PlanError(ValueError):
    """A plan the planner refuses: `code` is machine-readable, `details` names waypoint/joint/value/limit."""

    def __init__(self, code: str, message: str, **details: Any):
        super().__init__(message)
        self.code, self.message, self.details = code, message, details


# Refusals that another heading of the demonstrations' frame may cure: the arm's reach and range.
REACH_CODES = frozenset(("ik_residual", "joint_limit", "transfer_too_low", "joint_speed"))


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    # Where the data frame's origin goes in the base frame: the plate's top under the food. The origin is
    # the learned motion's lowest point, and the demonstrators push the fork through the slice to the plate
    # (cleaning detects that contact, and puts the lowest point at Z = 0; curvvae/data/synth.py does the
    # same); the sim's plate (services/sim_robot/config.py) lies on the table at z = 0 and is 0.015 m thick,
    # its banana slice on top of it. A higher origin would stop the tines inside the slice.
    food_xyz_m: tuple[float, float, float] = (0.5, 0.0, 0.015)
    # Heading of the data frame about the base's z, tried first: at 180° the demonstrator sits across the
    # plate from the arm, the heading at which the most motions fit the Gen3's wrist (bench/reach.py). The
    # plate is round, so where a motion does not fit at this heading the planner turns the frame about the
    # food's vertical by the offsets below: each heading is screened (`Planner._screen`), those that pass
    # are planned in full, the largest joint margin first, and the first whole plan (approach included)
    # that passes every check is taken.
    food_yaw_rad: float = math.pi
    food_yaw_offsets_rad: tuple[float, ...] = tuple(math.radians(d) for d in (
        0, 30, -30, 60, -60, 90, -90, 120, -120, 150, -150, 180))
    approach_height_m: float = 0.08  # come down onto the start from this far above it
    approach_step_m: float = 0.01  # approach waypoint spacing: travel ...
    approach_step_rad: float = math.radians(3.0)  # ... and rotation
    transfer_step_rad: float = 0.05  # joint-space transfer: largest joint change per waypoint
    clearance_m: float = 0.03  # the transfer keeps the fork tip this far above the learned motion's lowest point
    start_seeds: int = 12  # IK starts tried for the learned trajectory's first pose
    max_position_error_m: float = 1e-3  # IK residual a waypoint may keep
    max_rotation_error_rad: float = math.radians(1.0)
    min_limit_margin_rad: float = 0.02  # every limited joint stays this far inside its range
    # waypoints sent at least this far apart in time (half the learned motion's own spacing at 6.4 s): the
    # controller heads for each from the angles it measures, so a close one turns a lag into a large speed
    min_segment_s: float = 0.05
    min_approach_segment_s: float = 0.1  # the same for the approach, which moves at the limits' speed
    moving_above_rad_s: float = 0.02  # an arm whose joints are all slower than this is at rest (allow_for_motion)
    ik: IKConfig = IKConfig()
    timing: TimingConfig = TimingConfig()


@dataclasses.dataclass
class PlanReport:
    position_error_m: np.ndarray  # (N,) IK residual per waypoint
    rotation_error_rad: np.ndarray  # (N,)
    duration_s: float
    peak_joint_speed_rad_s: float
    peak_joint: str
    min_limit_margin_rad: float  # smallest distance of a limited joint to its limit (inf: none limited)
    min_margin_joint: str
    n_approach: int  # waypoints before the learned trajectory's first
    approach_duration_s: float  # from the start to the learned trajectory's first waypoint
    learned_duration_s: float  # from the learned trajectory's first waypoint to its last
    requested_duration_s: float | None  # what was asked of the learned part; None: as fast as the limits allow
    requested_met: bool  # the learned part lasts as requested (within 2 %); False when the limits forbid it
    food_yaw_deg: float  # the heading of the demonstrations' frame the plan uses (about the base's z)
    headings_tried: int  # headings planned in full: 1 when the preferred one fitted
    ik_s: float
    timing_s: float
    planning_s: float

    def summary(self) -> dict[str, Any]:
        return {"duration_s": self.duration_s, "waypoints": int(len(self.position_error_m)),
                "n_approach": self.n_approach, "approach_duration_s": self.approach_duration_s,
                "learned_duration_s": self.learned_duration_s,
                **({} if self.requested_duration_s is None else {"requested_duration_s": self.requested_duration_s}),
                "timing": "fastest" if self.requested_duration_s is None else "requested",
                "requested_met": self.requested_met, "food_yaw_deg": self.food_yaw_deg,
                "headings_tried": self.headings_tried, "max_position_error_m": float(self.position_error_m.max()),
                "max_rotation_error_rad": float(self.rotation_error_rad.max()),
                "peak_joint_speed_rad_s": self.peak_joint_speed_rad_s, "peak_joint": self.peak_joint,
                "min_limit_margin_rad": self.min_limit_margin_rad, "min_margin_joint": self.min_margin_joint,
                "planning_s": self.planning_s, "ik_s": self.ik_s, "timing_s": self.timing_s}


@dataclasses.dataclass
class Plan:
    q_rad: np.ndarray  # (N, 7) joint waypoints
    time_to_goal_s: np.ndarray  # (N,) cumulative from the start of execution
    tip_position_m: np.ndarray  # (N, 3) the fork-tip targets in the base frame
    tip_rotation: np.ndarray  # (N, 3, 3)
    report: PlanReport
    trajectory: TimedTrajectory  # the timed motion: waypoint i at its time_to_goal_s minus start_delay_s
    start_delay_s: float = 0.0  # added to every time so a moving arm can reach the first waypoint (see `allow_for_motion`)


class Planner:
    def __init__(self, kin: Kinematics, config: PlannerConfig = PlannerConfig()):
        self.kin, self.config = kin, config
        a = kin.limits.arrays()
        self._lo, self._hi = a["position_lo_rad"], a["position_hi_rad"]
        self._v_max, self._a_max = a["velocity_rad_s"], a["acceleration_rad_s2"]

    @property
    def limits(self) -> JointLimits:
        return self.kin.limits

    def plan(self, poses: np.ndarray, t_s: np.ndarray, q_now: np.ndarray, *, fastest: bool = False) -> Plan:
        """poses (n, 7) fork-tip poses in the data frame at times t_s (n,); q_now (7,) the arm's angles now.

        The learned part follows t_s where the joint limits allow it (else it is as fast as they allow);
        `fastest`: as fast as they allow, whatever t_s says.

        Plans at the preferred heading of the demonstrations' frame. Where the arm cannot follow the
        motion there, the other headings of `food_yaw_offsets_rad` are screened (`_screen`: a few poses
        of the motion, far cheaper than a plan) and planned in full in order of the joint margin the
        screen found, and the first plan that passes is returned; a motion that fits at no heading is
        refused with the preferred heading's reason.
        """
        t_start = time.perf_counter()
        c = self.config
        q_now = np.asarray(q_now, dtype=np.float64)
        poses = np.asarray(poses, dtype=np.float64)
        t_s = np.asarray(t_s, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) < 2 or t_s.shape != (len(poses),):
            raise PlanError("bad_trajectory", f"expected (n >= 2, 7) poses with n times, got {poses.shape} "
                                              f"and {t_s.shape} times")
        if not (np.isfinite(t_s).all() and (np.diff(t_s) > 0).all()):
            raise PlanError("bad_trajectory", "the trajectory's times must be finite and strictly increasing")
        requested = None if fastest else np.diff(t_s)
        self._check_inside(q_now[None, :], "the arm's current pose", 0.0)
        try:
            plan = self._plan_at(poses, requested, q_now, c.food_yaw_rad)
        except PlanError as e:
            if e.code not in REACH_CODES:
                raise
            first = e
        else:
            plan.report.planning_s = time.perf_counter() - t_start
            return plan
        others = [c.food_yaw_rad + o for o in c.food_yaw_offsets_rad if math.cos(o) < 1.0 - 1e-12]
        screened = [(m, yaw) for yaw in others if (m := self._screen(poses, q_now, yaw)) is not None]
        for k, (_, yaw) in enumerate(sorted(screened, key=lambda s: -s[0])):
            try:
                plan = self._plan_at(poses, requested, q_now, yaw)
            except PlanError as e:
                if e.code not in REACH_CODES:
                    raise
                continue
            plan.report.headings_tried = k + 2
            plan.report.planning_s = time.perf_counter() - t_start
            return plan
        if others:
            first.message = (f"{first.message} (and at no other heading of the demonstrations' frame about "
                             f"the food: {len(others)} screened, {len(screened)} planned)")
            first.args = (first.message,)
            first.details["headings_tried"] = 1 + len(screened)
        raise first

    def allow_for_motion(self, plan: Plan, q_then: np.ndarray, dq_then: np.ndarray, elapsed_s: float) -> Plan:
        """`plan`, made from the arm's angles q_then while it moved at dq_then, for an arm `elapsed_s` later.

        The controller moves each joint linearly from the angles it measures when it takes the plan to
        waypoint 0, and refuses a plan whose first step would pass a velocity limit. A plan starts at
        rest from q_then; where the arm was moving (faster than `moving_above_rad_s`: a preempted
        motion), it has moved on by up to |dq| * elapsed_s, and more where its motion was speeding up
        (at most a_max * elapsed_s^2 / 2, never faster than the velocity limit), so every time is put
        back by what the first step then needs at `speed_fraction` of the limits. An arm at rest (a
        held pose's measured speeds are noise) changes nothing.
        """
        dq = np.abs(np.asarray(dq_then, dtype=np.float64))
        if float(dq.max()) < self.config.moving_above_rad_s:
            return plan
        v = self.config.timing.speed_fraction * self._v_max
        gone = np.minimum(dq * elapsed_s + 0.5 * self._a_max * elapsed_s ** 2, self._v_max * elapsed_s)
        reach = np.abs(plan.q_rad[0] - q_then) + gone
        delay = float((reach / v).max()) - float(plan.time_to_goal_s[0])
        if delay <= 0.0:
            return plan
        r = dataclasses.replace(plan.report, duration_s=plan.report.duration_s + delay,
                                approach_duration_s=plan.report.approach_duration_s + delay)
        return dataclasses.replace(plan, time_to_goal_s=plan.time_to_goal_s + delay, report=r,
                                   start_delay_s=plan.start_delay_s + delay)

    def _screen(self, poses: np.ndarray, q_now: np.ndarray, food_yaw_rad: float) -> float | None:
        """A heading's chance: IK of the motion's first, lowest and last poses, chained from the arm's pose.

        Returns the smallest distance of a limited joint to its limit there, or None where one of the
        three is out of reach or past the margin: a few IK solves instead of a plan's hundreds.
        """
        c = self.config
        p, R = place(poses, c.food_xyz_m, food_yaw_rad)
        pick = [0, int(np.argmin(p[:, 2])), len(p) - 1]
        r = solve_path(self.kin, p[pick], R[pick], q_now, c.ik)
        limited = np.isfinite(self._lo)
        margin = float(np.minimum(r.q_rad - self._lo, self._hi - r.q_rad)[:, limited].min()) if limited.any() \
            else math.inf
        return margin if self._fine(r) and margin >= c.min_limit_margin_rad else None

    def _plan_at(self, poses: np.ndarray, requested_dt_s: np.ndarray | None, q_now: np.ndarray,
                 food_yaw_rad: float) -> Plan:
        """The plan with the demonstrations' frame at this heading about the food's vertical.

        requested_dt_s (n - 1,): the requested time between consecutive learned waypoints; None: fastest.
        """
        c = self.config
        p_traj, R_traj = place(poses, c.food_xyz_m, food_yaw_rad)
        t_ik = time.perf_counter()
        # the descent onto the start is solved upward from the learned start's solution, then reversed
        p_down, R_down = descent(p_traj[0], R_traj[0], height_m=c.approach_height_m, step_m=c.approach_step_m)
        learned, up = self._solve_learned(p_traj, R_traj, p_down, R_down, q_now)
        q_above = up.q_rad[-1] if len(p_down) else learned.q_rad[0]
        # a fork that is low (e.g. where the last motion ended, at the plate) first lifts straight up to the
        # height of the point above the start, so the transfer never sweeps it across the table
        M_now = self.kin.tip_pose(q_now)
        rise = (p_down[0][2] if len(p_down) else p_traj[0][2]) - M_now.translation[2]
        p_lift, R_lift = descent(M_now.translation, M_now.rotation, height_m=max(rise, 0.0), step_m=c.approach_step_m)
        lift = solve_path(self.kin, p_lift[::-1], R_lift[::-1], q_now, c.ik)
        q_from = lift.q_rad[-1] if len(p_lift) else q_now
        # the transfer to above the start, in joint space (any path in free space will do)
        q_transfer = transfer(q_from, q_above, c.transfer_step_rad)
        ik_s = time.perf_counter() - t_ik
        k = len(q_transfer)
        q_all = np.concatenate([lift.q_rad, q_transfer, up.q_rad[::-1], learned.q_rad])
        p_transfer, R_transfer = self._tip_poses(q_transfer)
        positions = np.concatenate([p_lift[::-1], p_transfer, p_down, p_traj])
        rotations = np.concatenate([R_lift[::-1], R_transfer, R_down, R_traj])
        ep = np.concatenate([lift.position_error_m, np.zeros(k), up.position_error_m[::-1], learned.position_error_m])
        er = np.concatenate([lift.rotation_error_rad, np.zeros(k), up.rotation_error_rad[::-1],
                             learned.rotation_error_rad])
        n_lift = len(p_lift)
        m = n_lift + k + len(p_down)
        self._check_residuals(ep, er, m)
        margin, margin_joint = self._check_inside(q_all, "waypoint", c.min_limit_margin_rad, m)
        self._check_clearance(positions[n_lift:n_lift + k], float(p_traj[:, 2].min()), n_lift)
        requested = None if requested_dt_s is None else RequestedTiming(m, requested_dt_s)
        try:
            timing = time_path(q_now, q_all, self._v_max, self._a_max, c.timing, requested)
        except TimingError as e:
            raise PlanError("timing_failed", str(e)) from None
        # the controller heads for each waypoint from the angles it measures, so a waypoint it reaches within a
        # few ticks turns a small lag into a large speed: keep waypoints at least min_segment_s apart
        keep = _thin(timing.time_to_goal_s, (m, len(q_all) - 1),
                     np.where(np.arange(len(q_all)) < m, c.min_approach_segment_s, c.min_segment_s))
        m = int(np.searchsorted(keep, m))
        q_all, positions, rotations, ep, er = q_all[keep], positions[keep], rotations[keep], ep[keep], er[keep]
        times = timing.time_to_goal_s[keep]
        prev = np.vstack([q_now[None, :], q_all[:-1]])
        speed = np.abs(q_all - prev) / np.diff(times, prepend=0.0)[:, None]  # (N, 7) the controller's linear moves
        i, j = np.unravel_index(int(np.argmax(speed / self._v_max)), speed.shape)
        if speed[i, j] > self._v_max[j] * (1 + 1e-9):
            raise PlanError("joint_speed", f"{self._where(i, m)}, {JOINT_NAMES[j]}: {speed[i, j]:.4f} rad/s exceeds "
                                           f"its limit {self._v_max[j]:.4f} rad/s", waypoint=int(i),
                            joint=JOINT_NAMES[j], value=float(speed[i, j]), limit=float(self._v_max[j]))
        t_learned = float(times[m])
        report = PlanReport(ep, er, float(times[-1]),
                            float(speed[i, j]), JOINT_NAMES[j], margin, margin_joint, m, t_learned,
                            float(times[-1]) - t_learned,
                            None if requested is None else requested.duration_s, timing.requested_met,
                            math.degrees(math.atan2(math.sin(food_yaw_rad), math.cos(food_yaw_rad))), 1, ik_s,
                            timing.timing_s, 0.0)
        return Plan(q_all, times, positions, rotations, report, timing.trajectory)

    # --- steps -------------------------------------------------------------------------------------

    def _solve_learned(self, p: np.ndarray, R: np.ndarray, p_down: np.ndarray, R_down: np.ndarray,
                       q_now: np.ndarray) -> tuple[IKResult, IKResult]:
        """The descent and the learned waypoints in joint space, from the best of several IK starts.

        Which IK branch the learned start lands on decides whether the motion (and the descent onto
        it, solved upward from there) stays inside the joint limits, so candidates - from the arm's
        pose, then seeded random ones - are tried in turn and the first that passes the residual
        check everywhere wins. A candidate is abandoned at its first waypoint out of reach (the rest
        could only fail too); if none passes, the one that got furthest is returned and the check
        refuses it, naming that waypoint.
        """
        c = self.config
        rng = np.random.default_rng(0)  # deterministic: the same request always gets the same plan
        lo = np.where(np.isfinite(self._lo), self._lo, -np.pi)
        hi = np.where(np.isfinite(self._hi), self._hi, np.pi)
        seeds = [q_now] + [rng.uniform(lo, hi) for _ in range(c.start_seeds)]
        give_up = (c.max_position_error_m, c.max_rotation_error_rad)
        best, best_reached = None, -1
        for seed in seeds:
            first = solve_path(self.kin, p[:1], R[:1], seed, c.ik)
            if not self._fine(first):
                continue
            q0 = unwrap(first.q_rad[0], q_now, self._lo)
            learned = solve_path(self.kin, p, R, q0, c.ik, give_up=give_up)
            up = solve_path(self.kin, p_down[::-1], R_down[::-1], q0, c.ik, give_up=give_up)
            if self._fine(learned) and self._fine(up):
                return learned, up
            reached = self._reached(learned) + self._reached(up)
            if reached > best_reached:
                best, best_reached = (learned, up), reached
        if best is None:  # not even the first pose: report it through the residual check
            best = (solve_path(self.kin, p, R, q_now, c.ik), solve_path(self.kin, p_down[::-1], R_down[::-1],
                                                                      q_now, c.ik))
        return best

    def _reached(self, r: IKResult) -> int:
        """How many waypoints of a path lie within the residual limits."""
        c = self.config
        return int(((r.position_error_m <= c.max_position_error_m) & (r.rotation_error_rad <= c.max_rotation_error_rad)).sum())

    def _fine(self, r: IKResult) -> bool:
        c = self.config
        return not ((r.position_error_m > c.max_position_error_m) | (r.rotation_error_rad > c.max_rotation_error_rad)).any()

    def _tip_poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fork-tip positions (n, 3) and rotations (n, 3, 3) of joint waypoints (one FK each)."""
        poses = [self.kin.tip_pose(qi) for qi in q]
        return (np.array([M.translation for M in poses]).reshape(-1, 3),
                np.array([M.rotation for M in poses]).reshape(-1, 3, 3))

    # --- checks ------------------------------------------------------------------------------------

    def _check_clearance(self, p_transfer: np.ndarray, z_low: float, offset: int) -> None:
        if not len(p_transfer):
            return
        floor = z_low + self.config.clearance_m
        low = int(np.argmin(p_transfer[:, 2]))
        if p_transfer[low, 2] < floor and p_transfer[low, 2] < p_transfer[0, 2] - 1e-9:
            i = offset + low
            raise PlanError("transfer_too_low", f"waypoint {i} (approach {i + 1}): the transfer from the arm's "
                                                f"pose would bring the fork tip down to z = {p_transfer[low, 2]:.3f} m, "
                                                f"below {floor:.3f} m (the motion's lowest point plus the clearance)",
                            waypoint=i, value=float(p_transfer[low, 2]), limit=floor)

    @staticmethod
    def _where(i: int, m: int) -> str:
        return f"waypoint {i} (approach {i + 1} of {m})" if i < m else f"waypoint {i} (trajectory {i - m + 1})"

    def _check_residuals(self, ep: np.ndarray, er: np.ndarray, m: int) -> None:
        c = self.config
        bad = np.flatnonzero((ep > c.max_position_error_m) | (er > c.max_rotation_error_rad))
        if len(bad):
            i = int(bad[0])
            raise PlanError("ik_residual", f"{self._where(i, m)}: the fork tip stays {ep[i] * 1e3:.2f} mm and "
                                           f"{math.degrees(er[i]):.2f}° from its target (limits "
                                           f"{c.max_position_error_m * 1e3:g} mm, "
                                           f"{math.degrees(c.max_rotation_error_rad):g}°): out of reach",
                            waypoint=i, value_m=float(ep[i]), value_rad=float(er[i]),
                            limit_m=c.max_position_error_m, limit_rad=c.max_rotation_error_rad, failed=len(bad))

    def _check_inside(self, q: np.ndarray, what: str, margin: float, m: int = 0) -> tuple[float, str]:
        """Smallest margin to a position limit over q (n, 7); PlanError if below `margin`."""
        limited = np.isfinite(self._lo)
        if not limited.any():
            return math.inf, ""
        room = np.minimum(q - self._lo, self._hi - q)[:, limited]  # (n, k)
        i, k = np.unravel_index(int(np.argmin(room)), room.shape)
        j = int(np.flatnonzero(limited)[k])
        if room[i, k] < margin:
            where = self._where(int(i), m) if what == "waypoint" else what
            limit = self._lo[j] if q[i, j] - self._lo[j] < self._hi[j] - q[i, j] else self._hi[j]
            raise PlanError("joint_limit", f"{where}, {JOINT_NAMES[j]}: {q[i, j]:.4f} rad is within {margin:g} rad "
                                           f"of its limit {limit:.4f} rad", waypoint=int(i), joint=JOINT_NAMES[j],
                            value=float(q[i, j]), limit=float(limit))
        return float(room[i, k]), JOINT_NAMES[j]


def _thin(times: np.ndarray, forced: tuple[int, ...], min_dt: np.ndarray) -> np.ndarray:
    """Indices of waypoints at `times` (from the start at 0) kept at least min_dt[i] apart; `forced` always kept.

    Going forward, waypoint i is kept once min_dt[i] has passed since the last kept one; a forced one
    is kept anyway, dropping the unforced ones kept less than its min_dt before it.
    """
    must = set(forced)
    keep: list[int] = []
    last = 0.0
    for i, (t, gap) in enumerate(zip(times.tolist(), np.broadcast_to(min_dt, times.shape).tolist())):
        if i in must:
            while keep and keep[-1] not in must and t - times[keep[-1]] < gap:
                keep.pop()
            keep.append(i)
            last = t
        elif t - last >= gap:
            keep.append(i)
            last = t
    return np.asarray(keep, dtype=int)
