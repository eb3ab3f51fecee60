"""The router's access control: who may do what on which key, derived from the key space.

Every key expression comes from `curvvae_proto.keys` (never spelled here), and each
role lists what it does in the system's own terms - publishes, subscribes, queries,
serves, holds a liveliness token, watches liveliness. `access_control(identity)`
turns that into Zenoh 1.x `access_control` (default deny) with one subject per role,
identified either by its user name (user/password authentication) or by the common
name of its client certificate (mutual TLS). The two shipped router configs in
deploy/zenoh/ are this module's output (`python -m services.router.acl --write`);
a test keeps them in step.

What each verb allows, as seen from the router (ingress = from that client,
egress = to it), established against Zenoh 1.10:

    publishes K   ingress put; egress declare_subscriber on K and on every subscription
                  that intersects K (a publisher only sends once it has heard of a matching
                  subscriber, and the router filters that declaration by the subscriber's
                  own key expression, e.g. `curvvae/events/**` for `curvvae/events/planner`)
    subscribes K  ingress declare_subscriber; egress put
    queries K     ingress query; egress reply
    serves K      ingress declare_queryable; egress query; ingress reply
    alive         ingress liveliness_token on <prefix>/alive/<role> (and on <prefix>/alive/<s> for each
                  service s in alive_as: the console holds its own token under a person's role)
    watches       ingress liveliness_query and declare_liveliness_subscriber, egress
                  liveliness_token, on <prefix>/alive/**

So "only the operator may put on fork/latent" holds because no other role has an
ingress `put` rule on it; a put from anyone else is dropped at the router.

Never opens a session: it only builds JSON (zenoh is used for key expression
intersection only).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import zenoh

from curvvae_proto.keys import KEYS, Keys

__all__ = ["IDENTITIES", "Role", "access_control", "roles", "router_config", "render"]

Identity = Literal["usrpwd", "mtls"]
IDENTITIES: tuple[Identity, ...] = ("usrpwd", "mtls")

# the verbs, as (message, flow) pairs the router filters on
_VERBS: dict[str, tuple[tuple[str, str], ...]] = {
    "publishes": (("put", "ingress"), ("declare_subscriber", "egress")),
    "subscribes": (("declare_subscriber", "ingress"), ("put", "egress")),
    "queries": (("query", "ingress"), ("reply", "egress")),
    "serves": (("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress")),
    "alive": (("liveliness_token", "ingress"),),
    "watches": (("liveliness_query", "ingress"), ("declare_liveliness_subscriber", "ingress"),
                ("liveliness_token", "egress")),
}


@dataclasses.dataclass(frozen=True)
class Role:
    """One identity on the bus: a service, the operator, or a read-only observer."""

    name: str  # user name and certificate common name
    help: str
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    alive: bool = False  # holds <prefix>/alive/<name>
    watches: bool = False  # sees every liveliness token
    alive_as: tuple[str, ...] = ()  # services it may also hold the liveliness token of (the console runs as a person's role)

    def keys_for(self, verb: str, keys: Keys) -> tuple[str, ...]:
        if verb == "alive":
            return ((keys.alive(self.name),) if self.alive else ()) + tuple(keys.alive(n) for n in self.alive_as)
        if verb == "watches":
            return (keys.alive_all,) if self.watches else ()
        return getattr(self, verb)


def roles(keys: Keys = KEYS) -> tuple[Role, ...]:
    """Every role of the system and what it needs, nothing more."""
    model_endpoints = (keys.model_trajectory_all, keys.model_info_all, keys.model_latent_search_all,
                       keys.model_list)
    # what a person (or a dashboard) watches: the commands, every event, the controller, the arm
    watched = (keys.fork_latent, keys.fork_baseline, keys.controller_hold, keys.events_all, keys.controller_state,
               keys.controller_trajectory, keys.robot_state, keys.robot_effort)
    looked_up = (*model_endpoints, keys.planner_plan, keys.planner_feasibility, keys.robot_snapshot,
                 keys.robot_food_state)
    return (
        Role("model_server", "serves latent -> trajectory, info, latent search and the model list",
             publishes=(keys.events("model_server"),), serves=model_endpoints, alive=True),
        Role("planner", "fork/latent and fork/baseline in, the controller's joint trajectory out; dry-run plans",
             publishes=(keys.controller_trajectory, keys.events("planner")),
             subscribes=(keys.fork_latent, keys.fork_baseline, keys.robot_state, keys.controller_state),
             queries=(keys.model_trajectory_all,), serves=(keys.planner_plan, keys.planner_feasibility), alive=True),
        Role("rt_controller", "the only source of joint efforts; follows the planner's trajectories",
             publishes=(keys.robot_effort, keys.controller_state, keys.events("rt_controller")),
             subscribes=(keys.robot_state, keys.controller_trajectory, keys.controller_hold), alive=True),
        Role("sim_robot", "the only source of joint state (the sim, or a Gen3 driver in its place)",
             publishes=(keys.robot_state, keys.events("sim_robot")), subscribes=(keys.robot_effort,),
             serves=(keys.robot_snapshot, keys.robot_food_place, keys.robot_food_state), alive=True),
        Role("operator", "the only role that may send a latent or a baseline to execute, ask the controller to "
             "hold or place food in the sim; watches everything (a person's tools, the latent console)",
             publishes=(keys.fork_latent, keys.fork_baseline, keys.controller_hold, keys.trials_prompt,
                        keys.trials_answer), subscribes=(*watched, keys.trials_prompt, keys.trials_answer),
             queries=(*looked_up, keys.robot_food_place), watches=True,
             alive_as=("console",)),
        Role("observer", "read-only: dashboards, a second screen, a read-only latent console, students; can never "
             "move the arm",
             subscribes=(*watched, keys.trials_prompt), queries=looked_up, watches=True, alive_as=("console",)),
        Role("recorder", "read-only: every stream, command and event into MCAP files; asks the model server and "
             "the planner's dry run once an execution's hold ends; can never move the arm",
             publishes=(keys.events("recorder"),), subscribes=(*watched, keys.trials_prompt, keys.trials_answer),
             queries=(keys.model_info_all, keys.model_trajectory_all, keys.planner_plan), alive=True),
    )


def _subject(role: Role, identity: Identity) -> dict:
    field = {"usrpwd": "usernames", "mtls": "cert_common_names"}[identity]
    return {"id": role.name, field: [role.name]}


def _meeting(published: Sequence[str], subscriptions: Sequence[str]) -> tuple[str, ...]:
    """The published keys plus every subscription key expression that intersects one of them."""
    out = list(published)
    for sub in subscriptions:
        if sub not in out and any(zenoh.KeyExpr(sub).intersects(zenoh.KeyExpr(k)) for k in published):
            out.append(sub)
    return tuple(out)


def access_control(identity: Identity, keys: Keys = KEYS) -> dict:
    """Zenoh's `access_control` section: default deny, one policy per role."""
    if identity not in IDENTITIES:
        raise ValueError(f"identity must be one of {', '.join(IDENTITIES)}, not {identity!r}")
    rules, policies = [], []
    every_subscription = [k for r in roles(keys) for k in r.subscribes]
    for role in roles(keys):
        ids = []
        for verb, pairs in _VERBS.items():
            key_exprs = role.keys_for(verb, keys)
            if not key_exprs:
                continue
            for message, flow in pairs:
                rule_id = f"{role.name} {verb}: {message} {flow}"
                exprs = _meeting(key_exprs, every_subscription) if (message, flow) == ("declare_subscriber",
                                                                                       "egress") else key_exprs
                rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": [message],
                              "key_exprs": list(exprs)})
                ids.append(rule_id)
        policies.append({"id": role.name, "rules": ids, "subjects": [role.name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [_subject(r, identity) for r in roles(keys)],
        "policies": policies,
    }


def router_config(identity: Identity, keys: Keys = KEYS) -> dict:
    """The router's Zenoh config file: the access control, and for mTLS, TLS links only.

    Endpoints, certificates and the password dictionary are not here: they are
    per-host and come from the router's settings (`/etc/curvvae/router.toml`, the unit).
    """
    conf: dict = {"access_control": access_control(identity, keys)}
    if identity == "mtls":
        # a plain-TCP listen endpoint added by mistake then fails the start instead of
        # opening a door without certificates
        conf["transport"] = {"link": {"protocols": ["tls"], "tls": {"enable_mtls": True}}}
    return conf


_HEADER = """\
// Zenoh router config for the CurvVAE system: {what}.
// GENERATED by `python -m services.router.acl --write` from the roles in
// services/router/acl.py and the key space in proto/curvvae_proto/keys.py;
// edit those, not this file (tests/deploy/test_zenoh_acl.py checks it is current).
//
// Default deny. Roles: {roles}.
// Identity: {identity}
// Endpoints, certificates and the password dictionary come from the router's
// settings (/etc/curvvae/router.toml and its systemd unit), not from this file.
"""

_IDENTITY_TEXT = {
    "usrpwd": "the user name of Zenoh user/password authentication (transport/auth/usrpwd);\n"
              "//   each service has its own 'user:password' credentials file.",
    "mtls": "the common name (CN) of the client certificate; TLS links only, client\n"
            "//   certificates required (mutual TLS), signed by the site's CA.",
}


def render(identity: Identity, keys: Keys = KEYS) -> str:
    """The file's text: a header saying what it is, then the config as JSON (valid JSON5)."""
    what = {"usrpwd": "access control + user/password", "mtls": "access control + mutual TLS"}[identity]
    header = _HEADER.format(what=what, roles=", ".join(r.name for r in roles(keys)),
                            identity=_IDENTITY_TEXT[identity])
    return header + _dumps(router_config(identity, keys)) + "\n"


def _dumps(value: object, indent: str = "") -> str:
    """JSON with objects spread over lines and every list of objects one object a line (reviewable diffs)."""
    inner = indent + "  "
    if isinstance(value, dict):
        items = [f"{inner}{json.dumps(k)}: {_dumps(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        items = [inner + json.dumps(v, separators=(", ", ": ")) for v in value]
        return "[\n" + ",\n".join(items) + f"\n{indent}]"
    return json.dumps(value, separators=(", ", ": "))


DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


def file_name(identity: Identity) -> str:
    return f"router-{identity}.json5"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.router.acl", description=__doc__.splitlines()[0])
    parser.add_argument("--identity", choices=IDENTITIES, help="print this variant (default: both, with --write)")
    parser.add_argument("--write", action="store_true", help=f"write every variant into {DEPLOY_DIR}")
    args = parser.parse_args(argv)
    if args.write:
        for identity in IDENTITIES:
            path = DEPLOY_DIR / file_name(identity)
            path.write_text(render(identity))
            print(f"wrote {path}")
        return 0
    sys.stdout.write(render(args.identity or "usrpwd"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
