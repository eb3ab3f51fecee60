"""Messages: one round-trip table, one test per validation rule, wire-level rejections."""

import dataclasses
import math

import msgpack
import numpy as np
import pytest

from curvvae_proto import (
    MESSAGES, ControllerState, ErrorReply, Event, JointTrajectory, ModelInfo,
    ProtoError, RobotEffort, RobotState, TrajectoryRequest,
)
from curvvae_proto.examples import message_examples

EXAMPLES = message_examples()


def wire_of(msg) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def bin_array(a, dtype="<f8") -> dict:
    a = np.asarray(a, dtype)
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


# ---------------------------------------------------------------------------
# round trip


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip(name):
    msg = EXAMPLES[name]
    data = msg.encode()
    back = type(msg).decode(data)
    assert back == msg
    assert back.encode() == data  # deterministic
    for f in dataclasses.fields(msg):
        v = getattr(back, f.name)
        if isinstance(v, np.ndarray):
            assert v.dtype == np.float64 and not v.flags.writeable


def test_every_message_has_a_round_trip_example_and_version():
    assert {type(m) for m in EXAMPLES.values()} == set(MESSAGES.values())
    for cls in MESSAGES.values():
        assert cls.SCHEMA_VERSION in cls.SUPPORTED_VERSIONS


def test_stream_messages_carry_stamp_and_seq():
    streams = {c for c in MESSAGES.values() if c.STREAM}
    assert streams == {Event, JointTrajectory, ControllerState, RobotEffort, RobotState}
    for cls in streams:
        assert {"stamp_s", "seq"} <= {f.name for f in dataclasses.fields(cls)}


def test_wire_map_starts_with_schema_version_then_declared_fields():
    msg = EXAMPLES["robot_state"]
    assert list(wire_of(msg)) == ["schema_version"] + [f.name for f in dataclasses.fields(msg)]


def test_large_arrays_are_typed_binary_and_small_vectors_plain_lists():
    w = wire_of(EXAMPLES["trajectory_reply"])
    assert w["poses"]["dtype"] == "<f8" and w["poses"]["shape"] == [2, 4, 7] and isinstance(w["poses"]["data"], bytes)
    assert isinstance(wire_of(EXAMPLES["robot_state"])["q_rad"], list)


def test_float32_arrays_decode_to_float64():
    w = wire_of(EXAMPLES["trajectory_request"])
    w["latents"] = bin_array([[0.5, -1.25]], "<f4")
    msg = TrajectoryRequest.decode(pack(w))
    assert msg.latents.dtype == np.float64 and msg.latents.tolist() == [[0.5, -1.25]]


def test_integer_numbers_are_accepted_where_floats_are_expected():
    w = wire_of(EXAMPLES["robot_effort"])
    w["tau_nm"], w["stamp_s"] = [1, 2, 3, 4, 5, 6, 7], 3
    msg = RobotEffort.decode(pack(w))
    assert msg.stamp_s == 3.0 and type(msg.stamp_s) is float and msg.tau_nm.tolist() == [1, 2, 3, 4, 5, 6, 7]


def test_construction_copies_caller_arrays_and_freezes_them():
    q = np.zeros(7)
    msg = RobotEffort(tau_nm=q, stamp_s=0.0, seq=0)
    q[0] = 5.0
    assert msg.tau_nm[0] == 0.0
    with pytest.raises(ValueError):
        msg.tau_nm[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.seq = 3


def test_json_depth_limit_is_16_containers():
    ModelInfo(model="m", info={"a": _nested_lists(15)})  # dict + 15 lists = 16


def test_json_trees_are_canonical():
    a = ModelInfo(model="m", info={"b": 1, "a": (1, 2.5)})
    b = ModelInfo(model="m", info={"a": [1, 2.5], "b": 1})
    assert a == b and a.encode() == b.encode()


def test_error_names_field_problem_and_index():
    with pytest.raises(ProtoError) as e:
        TrajectoryRequest(latents=[[0.0, 1.0, 2.0], [0.0, 1.0, math.nan]])
    assert str(e.value) == "TrajectoryRequest.latents: expected a finite number, got nan at [1][2]"
    assert isinstance(e.value, ValueError)


# ---------------------------------------------------------------------------
# construction rules: (example, field overrides, expected message fragment)

def _nested_lists(depth):
    tree = 1
    for _ in range(depth):
        tree = [tree]
    return tree


def _rep(name, **changes):
    return name, changes


_ENTRY = {"name": "m", "family": "pca", "setting": "pose", "latent_dim": 2, "data_dim": 7, "default": True,
          "source": "trained on 3 demonstrations", "latent_stats": "training"}


INVALID = [
    # TrajectoryRequest
    (*_rep("trajectory_request", latents=[[0.0, math.inf]]), "latents: expected a finite number, got inf at [0][1]"),
    (*_rep("trajectory_request", latents=np.zeros((10001, 1))), "latents: dimension K = 10001 is outside 1..10000"),
    (*_rep("trajectory_request", latents=np.zeros((1, 65))), "latents: dimension L = 65 is outside 1..64"),
    (*_rep("trajectory_request", latents=np.zeros((0, 3))), "K = 0 is outside 1..10000"),
    (*_rep("trajectory_request", latents=[0.0, 1.0]), "latents: expected shape (K, L), got (2,)"),
    (*_rep("trajectory_request", latents=[["a", "b"]]), "latents: expected an array of numbers"),
    (*_rep("trajectory_request", latents=[[1.0], [1.0, 2.0]]), "latents: expected an array of numbers"),
    (*_rep("trajectory_request", n_waypoints=1), "n_waypoints: expected an integer >= 2"),
    (*_rep("trajectory_request", n_waypoints=4097), "n_waypoints: expected an integer <= 4096"),
    (*_rep("trajectory_request", n_waypoints=True), "n_waypoints: expected an integer, got a bool"),
    (*_rep("trajectory_request", n_waypoints=4.0), "n_waypoints: expected an integer, got a number"),
    (*_rep("trajectory_request", duration_s=0.0), "duration_s: expected a number in (0, 3600], got 0.0"),
    (*_rep("trajectory_request", duration_s=3600.5), "duration_s: expected a number in (0, 3600]"),
    (*_rep("trajectory_request", duration_s=math.nan), "duration_s: expected a finite number, got nan"),
    (*_rep("trajectory_request", duration_s="6.4"), "duration_s: expected a number, got a string"),
    (*_rep("trajectory_request", model="a/b"), "model: expected a string matching regex"),
    (*_rep("trajectory_request", model="*"), "model: expected a string matching regex"),
    (*_rep("trajectory_request", model=3), "model: expected a string, got an integer"),
    (*_rep("trajectory_request", request_id="x" * 129), "request_id: expected a string of length <= 128"),
    # TrajectoryReply: shapes bind across fields
    (*_rep("trajectory_reply", model=""), "TrajectoryReply.model: expected a string of length >= 1"),
    (*_rep("trajectory_reply", t_s=[0.0, 0.1, 0.1, 0.3]), "t_s: expected strictly increasing values, got 0.1 after 0.1 at [2]"),
    (*_rep("trajectory_reply", t_s=[-0.1, 0.1, 0.2, 0.3]), "t_s: expected values in [0, inf], got -0.1 at [0]"),
    (*_rep("trajectory_reply", t_s=[0.0]), "t_s: length n = 1 is outside 2..4096"),
    (*_rep("trajectory_reply", poses=np.zeros((2, 5, 7))), "poses: dimension 5 does not match n = 4 set by an earlier field (axis 1)"),
    (*_rep("trajectory_reply", pose_names=("x", "y")), "pose_names: length 2 does not match D = 7"),
    (*_rep("trajectory_reply", pose_names=("",) * 7), "pose_names: expected a string of length >= 1, got 0 characters at [0]"),
    (*_rep("trajectory_reply", flags=[[]]), "flags: length 1 does not match K = 2"),
    (*_rep("trajectory_reply", flags=[[], [3]]), "flags: expected a string, got an integer at [1][0]"),
    (*_rep("trajectory_reply", flags=[[], "ood"]), "flags: expected a list, got str 'ood' at [1]"),
    (*_rep("trajectory_reply", latent_mahalanobis=[0.5]), "latent_mahalanobis: length 1 does not match K = 2"),
    (*_rep("trajectory_reply", latent_mahalanobis=[0.5, -1.0]), "latent_mahalanobis: expected values in [0, inf], got -1.0 at [1]"),
    (*_rep("trajectory_reply", latent_mahalanobis=[0.5, math.nan]), "latent_mahalanobis: expected a finite number, got nan at [1]"),
    # ModelInfo: JSON trees
    (*_rep("model_info", info=[1, 2]), "info: expected a dict, got list"),
    (*_rep("model_info", info={"a": math.inf}), "info: expected a finite number, got inf at ['a']"),
    (*_rep("model_info", info={1: "a"}), "info: expected a string, got an integer (a map key)"),
    (*_rep("model_info", info={"a": b"raw"}), "info: expected a JSON value"),
    (*_rep("model_info", info={"a": 2**64}), "info: expected an integer that fits 64 bits"),
    (*_rep("model_info", info={"a": _nested_lists(16)}), "info: expected nesting of at most 16 levels"),
    # ModelList
    (*_rep("model_list", models=[{"name": "m", "family": "pca"}]), "models: missing key(s) 'setting', 'latent_dim', 'data_dim', 'default', 'source', 'latent_stats' at [0]"),
    (*_rep("model_list", models=[{**_ENTRY, "latent_dim": 0}]), "models: expected an integer >= 1, got 0 at [0]['latent_dim']"),
    (*_rep("model_list", models=[{**_ENTRY, "default": 1}]), "models: expected a bool, got an integer at [0]['default']"),
    (*_rep("model_list", models=[{**_ENTRY, "source": ""}]), "models: expected a string of length >= 1, got 0 characters at [0]['source']"),
    (*_rep("model_list", models=[{**_ENTRY, "latent_stats": "guessed"}]), "models: expected one of 'training', 'prior', got 'guessed' at [0]['latent_stats']"),
    (*_rep("model_list", models=[{**_ENTRY, "name": n, "default": False} for n in "aa"]), "models: duplicate model name 'a' at [1]['name']"),
    (*_rep("model_list", models=[{**_ENTRY, "name": n, "default": True} for n in "ab"]), "models: expected at most one default model, got 2 at [1]['default']"),
    # ErrorReply, Event
    (*_rep("error_reply", code="Bad Request"), "code: expected a string matching regex"),
    (*_rep("error_reply", message="x" * 4097), "message: expected a string of length <= 4096"),
    (*_rep("event", level="debug"), "level: expected one of 'info', 'warning', 'error', got 'debug'"),
    (*_rep("event", service="planner/x"), "service: expected a string matching regex"),
    (*_rep("event", stamp_s=-1.0), "stamp_s: expected a number in [0, inf], got -1.0"),
    (*_rep("event", seq=-1), "seq: expected an integer >= 0"),
    (*_rep("event", details={"t": math.nan}), "details: expected a finite number, got nan at ['t']"),
    # LatentCommand
    (*_rep("latent_command", latent=[0.0] * 65), "latent: expected an array of length <= 64"),
    (*_rep("latent_command", latent=[]), "latent: length L = 0 is outside 1..64"),
    (*_rep("latent_command", latent=[0.0, True]), "latent: expected a number, got a bool at [1]"),
    (*_rep("latent_command", latent=[0.0, "1"]), "latent: expected a number, got a string at [1]"),
    (*_rep("latent_command", duration_s=-1.0), "duration_s: expected a number in (0, 3600], got -1.0"),
    # JointTrajectory
    (*_rep("joint_trajectory", q_rad=np.zeros((2, 6))), "q_rad: expected dimension 7, got 6"),
    (*_rep("joint_trajectory", time_to_goal_s=[0.0, 1.0]), "time_to_goal_s: expected values in (0, inf], got 0.0 at [0]"),
    (*_rep("joint_trajectory", time_to_goal_s=[1.0, 0.5]), "time_to_goal_s: expected strictly increasing values, got 0.5 after 1.0 at [1]"),
    (*_rep("joint_trajectory", time_to_goal_s=[1.0]), "time_to_goal_s: length 1 does not match N = 2"),
    # ControllerState
    (*_rep("controller_state", mode="RUNNING"), "mode: expected one of 'IDLE', 'TRACKING', 'HOLD', 'FAULT', got 'RUNNING'"),
    (*_rep("controller_state", progress=1.5), "progress: expected a number in [0, 1], got 1.5"),
    (*_rep("controller_state", tau_cmd_nm=[0.0] * 6), "tau_cmd_nm: expected length 7, got 6"),
    (*_rep("controller_state", loop_period_us_max=-3.0), "loop_period_us_max: expected a number in [0, inf]"),
    (*_rep("controller_state", overruns=-1), "overruns: expected an integer >= 0"),
    # RobotEffort, RobotState
    (*_rep("robot_effort", tau_nm=[0.0] * 6 + [math.nan]), "tau_nm: expected a finite number, got nan at [6]"),
    (*_rep("robot_state", tip_quat_wxyz=[1.0, 0.0, 0.0, 0.01]), "tip_quat_wxyz: expected a unit vector (|norm - 1| <= 1e-06), got norm"),
    (*_rep("robot_state", tip_position_m=[0.0, 0.0]), "tip_position_m: expected length 3, got 2"),
    (*_rep("robot_state", contacts=["ok", ""]), "contacts: expected a string of length >= 1, got 0 characters at [1]"),
    (*_rep("robot_state", contacts="tool_frame"), "contacts: expected a list, got str"),
    # SnapshotRequest, Snapshot
    (*_rep("snapshot_request", width_px=8), "width_px: expected an integer >= 16"),
    (*_rep("snapshot_request", height_px=4000), "height_px: expected an integer <= 1080"),
    (*_rep("snapshot", png="iVBORw0KGgo="), "png: expected bytes, got str"),
    (*_rep("snapshot", png=b"GIF89a" + bytes(40)), "png: expected a PNG (signature and IHDR chunk)"),
    (*_rep("snapshot", png=b"\x89PNG"), "png: expected bytes (msgpack bin) of length >= 33"),
    (*_rep("snapshot", width_px=3), "png: image is 2x2 px, width_px x height_px say 3x2"),
    # PlanReply
    (*_rep("plan_reply", time_to_goal_s=[0.5, 0.5]), "time_to_goal_s: expected strictly increasing values"),
    (*_rep("plan_reply", tip_position_m=[[0.5, 0.0, 0.25]]), "tip_position_m: dimension 1 does not match N = 2"),
    (*_rep("plan_reply", position_error_m=[-0.1, 0.0]), "position_error_m: expected values in [0, inf]"),
    (*_rep("plan_reply", n_approach=2), "n_approach: expected fewer than the 2 waypoints, got 2"),
    (*_rep("plan_reply", duration_s=0.0), "duration_s: expected a number in (0, inf]"),
    # LatentSearchRequest, LatentSearchReply
    (*_rep("latent_search_request", tilt_deg=[]), "tilt_deg: length K = 0 is outside 1..16"),
    (*_rep("latent_search_request", tilt_deg=[30.0] * 17), "tilt_deg: length K = 17 is outside 1..16"),
    (*_rep("latent_search_request", tilt_deg=[30.0, 190.0]), "tilt_deg: expected values in [0, 180], got 190.0 at [1]"),
    (*_rep("latent_search_request", tilt_deg=[-5.0]), "tilt_deg: expected values in [0, 180], got -5.0 at [0]"),
    (*_rep("latent_search_request", tilt_tol_deg=0.0), "tilt_tol_deg: expected a number in (0, 10], got 0.0"),
    (*_rep("latent_search_request", latent_bound=-3.0), "latent_bound: expected a number in (0, 100], got -3.0"),
    (*_rep("latent_search_request", reference_latent=[0.0, math.nan]), "reference_latent: expected a finite number, got nan at [1]"),
    (*_rep("latent_search_reply", reached=[True]), "reached: length 1 does not match K = 2"),
    (*_rep("latent_search_reply", reached=[True, 1]), "reached: expected a bool, got an integer at [1]"),
    (*_rep("latent_search_reply", latents=[[0.0, 0.0, 0.0]]), "latents: dimension 1 does not match K = 2 set by an earlier field (axis 0)"),
    (*_rep("latent_search_reply", tilt_deg=[30.0, 181.0]), "tilt_deg: expected values in [0, 180], got 181.0 at [1]"),
    (*_rep("latent_search_reply", prong_line_deg=[0.0, 95.0]), "prong_line_deg: expected values in [-90, 90], got 95.0 at [1]"),
    (*_rep("latent_search_reply", latent_mahalanobis=[-1.0, 0.0]), "latent_mahalanobis: expected values in [0, inf], got -1.0 at [0]"),
    (*_rep("latent_search_reply", notes=["", ""]), "notes: expected a note exactly where a target was not reached, got '' for reached=False at [1]"),
    (*_rep("latent_search_reply", notes=["why", "x"]), "notes: expected a note exactly where a target was not reached, got 'why' for reached=True at [0]"),
    (*_rep("latent_search_reply", prong_axis_fork=[1.0, 1.0, 0.0]), "prong_axis_fork: expected a unit vector"),
    # FeasibilityRequest, FeasibilityReply
    (*_rep("feasibility_request", axes=[1, 1]), "FeasibilityRequest.axes: expected two different latent indices, got 1 twice"),
    (*_rep("feasibility_request", axes=[0, 3]), "FeasibilityRequest.axes: index 3 is outside the latent's 3 coordinates at [1]"),
    (*_rep("feasibility_request", axes=[0]), "FeasibilityRequest.axes: expected length 2, got 1"),
    (*_rep("feasibility_request", axes=[0, -1]), "FeasibilityRequest.axes: expected an integer >= 0"),
    (*_rep("feasibility_request", latent=[0.5]), "FeasibilityRequest.latent: length L = 1 is outside 2..64"),
    (*_rep("feasibility_request", hi=[2.0, -1.5]), "FeasibilityRequest.hi: expected hi > lo on the y axis, got lo = -1.5, hi = -1.5 at [1]"),
    (*_rep("feasibility_request", lo=[-2.0, math.nan]), "FeasibilityRequest.lo: expected a finite number, got nan at [1]"),
    (*_rep("feasibility_request", hi=[2.0, 1e3]), "FeasibilityRequest.hi: expected values in [-100, 100], got 1000.0 at [1]"),
    (*_rep("feasibility_request", n=1), "FeasibilityRequest.n: expected an integer >= 2"),
    (*_rep("feasibility_request", n=82), "FeasibilityRequest.n: expected an integer <= 81"),
    (*_rep("feasibility_request", fastest=True), "FeasibilityRequest.fastest: asks for the fastest motion and duration_s = 4.8 s: give one"),
    (*_rep("hold_command", reason=""), "HoldCommand.reason: expected a string of length >= 1"),
    (*_rep("hold_command", reason="x" * 201), "HoldCommand.reason: expected a string of length <= 200"),
    (*_rep("baseline_command", baseline=""), "BaselineCommand.baseline: expected a string of length >= 1"),
    (*_rep("baseline_command", baseline="a/b"), "BaselineCommand.baseline: expected a string matching"),
    (*_rep("baseline_command", prong_deg=89.5), "BaselineCommand.prong_deg: expected a number in [0, 89], got 89.5"),
    (*_rep("baseline_command", line_deg=-1.0), "BaselineCommand.line_deg: expected a number in [0, 80], got -1.0"),
    (*_rep("baseline_command", azimuth_deg=float("nan")), "BaselineCommand.azimuth_deg: expected a finite number"),
    (*_rep("baseline_command", insertion_depth_m=0.0), "BaselineCommand.insertion_depth_m: expected a number in [0.001, 0.2]"),
    (*_rep("baseline_command", lift_height_m=1.0), "BaselineCommand.lift_height_m: expected a number in [0.001, 0.5]"),
    (*_rep("baseline_command", fastest=True), "BaselineCommand.fastest: asks for the fastest motion and duration_s = 4.8 s: give one"),
    # FoodPlaceRequest, FoodState
    (*_rep("food_place_request", plate="glass"), "FoodPlaceRequest.plate: expected one of '', 'paper', 'ceramic', got 'glass'"),
    (*_rep("food_place_request", plate="custom"), "FoodPlaceRequest.plate: expected one of '', 'paper', 'ceramic', got 'custom'"),
    (*_rep("food_place_request", friction=0.5), "FoodPlaceRequest.friction: a plate preset ('ceramic') and a friction (0.5) are given: give one"),
    (*_rep("food_place_request_friction", friction=0.0), "FoodPlaceRequest.friction: expected a number in (0, 2], got 0.0"),
    (*_rep("food_place_request", jitter_m=0.06), "FoodPlaceRequest.jitter_m: expected a number in [0, 0.05], got 0.06"),
    (*_rep("food_place_request", jitter_m=-0.001), "FoodPlaceRequest.jitter_m: expected a number in [0, 0.05]"),
    (*_rep("food_place_request", seed=-1), "FoodPlaceRequest.seed: expected an integer >= 0"),
    (*_rep("food_place_request", seed=2**32), "FoodPlaceRequest.seed: expected an integer <= 4294967295"),
    (*_rep("food_state", position_m=[0.5, float("nan"), 0.0]), "FoodState.position_m: expected a finite number, got nan at [1]"),
    (*_rep("food_state", quat_wxyz=[0.0, 1.0, 0.0, 0.1]), "FoodState.quat_wxyz: expected a unit vector"),
    (*_rep("food_state", depth_m=-0.001), "FoodState.depth_m: expected a number in [0, inf]"),
    (*_rep("food_state", tines_in=17), "FoodState.tines_in: expected an integer <= 16"),
    (*_rep("food_state", plate="glass"), "FoodState.plate: expected one of 'paper', 'ceramic', 'custom', got 'glass'"),
    (*_rep("food_state", friction=0.0), "FoodState.friction: expected a number in (0, 2], got 0.0"),
    (*_rep("food_state", skewered=1), "FoodState.skewered: expected a bool"),
    (*_rep("food_state", released_at_s=-1.0), "FoodState.released_at_s: expected a number in [0, inf]"),
    (*_rep("food_state", displacement_m=[0.0, 0.0]), "FoodState.displacement_m: expected length 3, got 2"),
    # TrialPrompt, TrialAnswer
    (*_rep("trial_prompt", answers=("placed",)), "TrialPrompt.answers: the judge step allows success, missed, slid, fell, got ['placed']"),
    (*_rep("trial_prompt", answers=()), "TrialPrompt.answers: the judge step allows"),
    (*_rep("trial_prompt", step=""), "TrialPrompt.step: an open prompt names its trial_id and step"),
    (*_rep("trial_prompt", step="eat"), "TrialPrompt.step: expected one of '', 'place', 'judge', got 'eat'"),
    (*_rep("trial_answer", answer="placed"), "TrialAnswer.answer: the judge step allows success, missed, slid, fell, got 'placed'"),
    (*_rep("trial_answer", who="robot"), "TrialAnswer.who: expected one of 'console', 'terminal', got 'robot'"),
    (*_rep("trial_answer", trial_id=""), "TrialAnswer.trial_id: expected a string of length >= 1"),
    (*_rep("feasibility_reply", n=4), "FeasibilityReply.n: expected the 3 grid points of x and y, got 4"),
    (*_rep("feasibility_reply", y=[-1.5, 0.0]), "FeasibilityReply.y: length 2 does not match G = 3"),
    (*_rep("feasibility_reply", x=[0.0, 0.0, 2.0]), "FeasibilityReply.x: expected strictly increasing values"),
    (*_rep("feasibility_reply", verdict_codes=[]), "FeasibilityReply.verdict_codes: length V = 0 is outside 1..64"),
    (*_rep("feasibility_reply", verdict_codes=["ik_residual", "planned", "a", "b"]), "FeasibilityReply.verdict_codes: expected 'planned' first, got 'ik_residual' at [0]"),
    (*_rep("feasibility_reply", verdict_codes=["planned", "a", "a", "b"]), "FeasibilityReply.verdict_codes: duplicate code 'a' at [2]"),
    (*_rep("feasibility_reply", verdict=[[1, 0, 2], [0, 0, 4], [1, 0, 1]]), "FeasibilityReply.verdict: index 4 is beyond the 4 verdict codes at [1][2]"),
    (*_rep("feasibility_reply", verdict=[[1, 0, 2], [0, 0], [1, 0, 1]]), "FeasibilityReply.verdict: length 2 does not match G = 3 set by an earlier field at [1]"),
    (*_rep("feasibility_reply", verdict=[[0, 0, 2], [0, 0, 3], [1, 0, 1]]), "FeasibilityReply.duration_s: expected a duration > 0 exactly where the verdict is 'planned', got 0 s for 'planned' at [0][0]"),
    (*_rep("feasibility_reply", tilt_deg=np.full((3, 3), 181.0)), "FeasibilityReply.tilt_deg: expected values in [0, 180], got 181.0 at [0][0]"),
    (*_rep("feasibility_reply", duration_s=np.ones((3, 2))), "FeasibilityReply.duration_s: dimension 2 does not match G = 3"),
    (*_rep("feasibility_reply", q_rad=[0.0] * 6), "FeasibilityReply.q_rad: expected length 7, got 6"),
    (*_rep("feasibility_reply", model=""), "FeasibilityReply.model: expected a string of length >= 1"),
]


@pytest.mark.parametrize("name,changes,fragment", INVALID, ids=[f"{n}-{','.join(c)}" for n, c, _ in INVALID])
def test_construction_rejects(name, changes, fragment):
    msg = EXAMPLES[name]
    with pytest.raises(ProtoError) as e:
        dataclasses.replace(msg, **changes)
    assert str(e.value).startswith(type(msg).__name__ + ".")
    assert fragment in str(e.value)


def test_every_message_class_has_a_rejection_case():
    assert {type(EXAMPLES[n]) for n, _, _ in INVALID} == set(MESSAGES.values())


# ---------------------------------------------------------------------------
# wire rules: (example, how to break the decoded map, expected fragment)

def _set(key, value):
    def f(w):
        w[key] = value
        return w
    return f


def _drop(key):
    def f(w):
        del w[key]
        return w
    return f


def _set_bin(key, sub, value):
    def f(w):
        w[key][sub] = value
        return w
    return f


WIRE_INVALID = [
    ("robot_effort", _set("extra", 1), "RobotEffort: unknown field(s) 'extra'"),
    ("robot_effort", _drop("seq"), "RobotEffort: missing field(s) 'seq'"),
    ("robot_effort", _drop("schema_version"), "RobotEffort.schema_version: missing (this decoder reads 1)"),
    ("robot_effort", _set("schema_version", 2), "RobotEffort.schema_version: unsupported version int 2"),
    ("robot_effort", _set("schema_version", True), "RobotEffort.schema_version: unsupported version bool True"),
    ("robot_effort", _set("schema_version", "1"), "unsupported version str '1'"),
    # version 2 entries carry source and latent_stats: a version 1 list is refused, not misread
    ("model_list", _set("schema_version", 1), "ModelList.schema_version: unsupported version int 1 (this decoder reads 2)"),
    ("robot_effort", lambda w: [w], "RobotEffort: expected a msgpack map, got an array"),
    ("robot_effort", _set("tau_nm", bin_array(np.zeros(7))), "RobotEffort.tau_nm: expected an array, got a map"),
    ("robot_effort", _set("tau_nm", [0.0] * 65), "RobotEffort.tau_nm: expected an array of length <= 64"),
    ("robot_effort", _set("tau_nm", [None] * 7), "RobotEffort.tau_nm: expected a number, got nil at [0]"),
    ("robot_effort", _set("stamp_s", None), "RobotEffort.stamp_s: expected a number, got nil"),
    ("trajectory_request", _set("latents", [[0.0, 1.0]]), "TrajectoryRequest.latents: expected a map, got an array"),
    ("trajectory_request", _set_bin("latents", "dtype", "<i4"), "TrajectoryRequest.latents.dtype: expected one of '<f8', '<f4', got '<i4'"),
    ("trajectory_request", _set_bin("latents", "dtype", ">f8"), "latents.dtype: expected one of '<f8', '<f4', got '>f8'"),
    ("trajectory_request", _set_bin("latents", "dtype", ["<f8"]), "latents.dtype: expected a string, got an array"),
    ("trajectory_request", _set_bin("latents", "shape", [2, 2]), "TrajectoryRequest.latents.data: expected 32 bytes for shape [2, 2] <f8, got 48"),
    ("trajectory_request", _set_bin("latents", "shape", [6]), "latents.shape: expected a shape of 2 non-negative integers"),
    ("trajectory_request", _set_bin("latents", "shape", [-2, -3]), "latents.shape: expected a shape of 2 non-negative integers"),
    ("trajectory_request", _set_bin("latents", "shape", [2.0, 3.0]), "latents.shape[0]: expected an integer, got a number"),
    ("trajectory_request", _set_bin("latents", "data", "abc"), "latents.data: expected bytes (msgpack bin), got a string"),
    ("trajectory_request", _set_bin("latents", "order", "C"), "latents: unknown field(s) 'order'"),
    ("trajectory_request", _set("latents", bin_array([[0.0, np.nan]])), "TrajectoryRequest.latents: expected a finite number, got nan at [0][1]"),
    ("latent_command", _set("duration_s", "6.4"), "LatentCommand.duration_s: expected a number or nil, got a string"),
    ("snapshot", _set("png", "not bin"), "Snapshot.png: expected bytes (msgpack bin), got a string"),
    ("latent_search_request", _set("tilt_deg", bin_array([30.0])), "LatentSearchRequest.tilt_deg: expected an array, got a map"),
    ("latent_search_reply", _set("latents", [[0.0, 0.0, 0.0]] * 2), "LatentSearchReply.latents: expected a map, got an array"),
]


@pytest.mark.parametrize("name,breaker,fragment", WIRE_INVALID, ids=[f[2][:40] for f in WIRE_INVALID])
def test_decode_rejects(name, breaker, fragment):
    msg = EXAMPLES[name]
    with pytest.raises(ProtoError) as e:
        type(msg).decode(pack(breaker(wire_of(msg))))
    assert fragment in str(e.value)


def _with_duplicate_seq() -> bytes:
    """robot_state's bytes with a second 'seq' entry: one more in the map header, the pair appended."""
    data = EXAMPLES["robot_state"].encode()
    assert 0x80 <= data[0] < 0x8f
    return bytes([data[0] + 1]) + data[1:] + pack("seq") + pack(1)


@pytest.mark.parametrize("data,fragment", [
    (EXAMPLES["robot_state"].encode()[:-3], "not a valid msgpack payload"),          # truncated
    (EXAMPLES["robot_state"].encode() + b"\x00", "not a valid msgpack payload"),     # trailing bytes
    (b"", "not a valid msgpack payload"),
    (b"\xc1", "not a valid msgpack payload"),                                          # never-used byte
    (pack(msgpack.ExtType(5, b"x")), "expected a msgpack map, got a msgpack extension type"),
    (pack(msgpack.Timestamp(1, 0)), "expected a msgpack map, got a msgpack extension type"),
    (_with_duplicate_seq(), "duplicate map key str 'seq'"),
    (b"\x81\x01\x01", "expected a string, got an integer (a map key)"),               # int map key
    (EXAMPLES["robot_state"].encode().replace(b"tool_frame", b"\xff\xfeol_frame"), "not a valid msgpack payload"),  # bad UTF-8
    (b"\x80" , "RobotState.schema_version: missing"),
    ("a string", "expected bytes, got str"),
    (None, "expected bytes, got NoneType"),
])
def test_decode_rejects_bad_bytes(data, fragment):
    with pytest.raises(ProtoError) as e:
        RobotState.decode(data)
    assert fragment in str(e.value)
    assert str(e.value).startswith("RobotState")


def test_decode_accepts_bytearray_and_memoryview():
    data = EXAMPLES["robot_state"].encode()
    assert RobotState.decode(bytearray(data)) == RobotState.decode(memoryview(data)) == EXAMPLES["robot_state"]


def test_omitted_defaulted_fields_take_their_defaults():
    msg = TrajectoryRequest.decode(pack({"schema_version": 1, "latents": bin_array([[1.0]])}))
    assert (msg.model, msg.n_waypoints, msg.duration_s, msg.request_id) == ("", 64, 6.4, "")


def test_bytes_are_bin_on_the_wire_and_base64_in_the_meaning():
    snap = EXAMPLES["snapshot"]
    assert type(wire_of(snap)["png"]) is bytes
    assert type(snap.png) is bytes and type(snap.to_dict()["png"]) is str
    assert type(snap).from_dict(snap.to_dict()) == snap
    with pytest.raises(ProtoError, match="Snapshot.png: expected base64 text"):
        type(snap).from_dict({**snap.to_dict(), "png": "not base64!"})
    with pytest.raises(ProtoError, match="Snapshot.png: expected base64 text, got bytes"):
        type(snap).from_dict({**snap.to_dict(), "png": snap.png})


def test_from_dict_is_as_strict_as_decode():
    with pytest.raises(ProtoError, match="unknown field"):
        ErrorReply.from_dict({"code": "internal", "message": "m", "oops": 1})
    with pytest.raises(ProtoError, match="missing field"):
        ErrorReply.from_dict({"code": "internal"})


# ---------------------------------------------------------------------------
# trusted construction (producers' hot paths)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_trusted_builds_the_same_message_and_bytes(name):
    msg = EXAMPLES[name]
    fields = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    copy = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in fields.items()}
    fast = type(msg).trusted(**copy)
    assert fast == msg and fast.encode() == msg.encode()
    assert all(not a.flags.writeable for a in vars(fast).values() if isinstance(a, np.ndarray))


def test_trusted_fills_defaults_and_refuses_unknown_or_missing_fields():
    ok = ErrorReply.trusted(code="bad_request", message="no")
    assert ok.request_id == "" and ok == ErrorReply(code="bad_request", message="no")
    with pytest.raises(TypeError, match="unknown field"):
        ErrorReply.trusted(code="x", message="y", colour="red")
    with pytest.raises(TypeError, match=r"missing field\(s\) 'message'"):
        ErrorReply.trusted(code="x")


def test_what_trusted_sends_is_still_checked_by_the_receiver():
    bad = ErrorReply.trusted(code="not a code!", message="m")  # the producer broke its promise
    with pytest.raises(ProtoError, match="ErrorReply.code"):
        ErrorReply.decode(bad.encode())


def test_a_trajectory_reply_holds_as_many_trajectories_as_a_request_may_ask_for():
    """K up to TrajectoryRequest's 10000 (a feasibility map's 41 x 41 = 1681 latents in one batch)."""
    k = 1681
    from curvvae_proto.messages import TrajectoryReply

    reply = TrajectoryReply(model="curvvae", t_s=[0.0, 1.0], poses=np.zeros((k, 2, 3)), pose_names=("x_m", "y_m", "z_m"),
                            flags=[[] for _ in range(k)], latent_mahalanobis=np.ones(k))
    back = TrajectoryReply.decode(reply.encode())
    assert len(back.flags) == k and back.poses.shape == (k, 2, 3)


def test_a_shape_symbol_without_limits_is_refused_where_the_message_is_declared():
    from curvvae_proto.codec import Floats, Message, message, wire

    with pytest.raises(TypeError, match=r"Orphan: shape symbol\(s\) M have no limits in DIMS"):
        @message
        class Orphan(Message):
            DIMS = {"K": (1, 4)}
            values: np.ndarray = wire(Floats(("K", "M"), wire="bin"))
