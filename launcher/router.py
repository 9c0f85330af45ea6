"""``deepracing router``: a Zenoh router through the Python API, for deployments without zenohd.

zenohd is not installable from our registries; the ``eclipse-zenoh`` wheel every role already has
runs the same router code in ``mode: "router"``. It reads zenohd's config format (JSON5, ``--config``),
so a production site can swap in zenohd with the same file (``--print-config`` writes it).
Plugins (REST, storages) are zenohd's only: this router routes, with TLS and access control.

``deployment_acl`` builds Zenoh's access control for a fleet from its car ids and server names:
under mutual TLS each certificate's common name (``deepracing certs``) is one subject, and
whatever no rule allows is denied.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from protocol import keys

# a declaration says only that someone subscribes or answers; the router passes every one out so
# that publishers' matching and write filtering work, and guards the data itself (put/query/reply)
_DECLARATIONS = ["declare_subscriber", "declare_queryable"]


def _rule(rid: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def agent_cn(car: str) -> str:
    return f"agent-{keys.check_car_id(car)}"


def controller_cn(car: str) -> str:
    return f"controller-{keys.check_car_id(car)}"


def server_cn(name: str) -> str:
    return f"server-{keys.check_car_id(name)}"


def deployment_acl(
    cars: list[str], servers: list[str], observers: list[str] = (), interfaces: list[str] | None = None
) -> dict[str, Any]:
    """Zenoh's ``access_control`` section: per car, its agent and controller; the servers; read-only observers.

    * ``agent-<car>`` publishes only that car's frame, telemetry and raw telemetry, receives only its
      commands, and declares only ``alive/agent/<car>``;
    * ``controller-<car>`` publishes only that car's commands, receives only its predictions and
      telemetry and the servers' liveliness, declares only ``alive/controller/<car>``;
    * ``server-<name>`` receives every car's frames, publishes predictions, answers predict queries,
      declares only ``alive/server/<name>``: only servers can make a controller believe in a server;
      it sees the other servers' tokens (they split the cars between them: docs/scale-out.md);
    * observers (CNs given as they are) receive everything and may query predictions, publish nothing.
    """
    rules: list[dict[str, Any]] = [_rule("declarations-out", "egress", _DECLARATIONS, [f"{keys.ROOT}/**"])]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def subject(sid: str, cn: str) -> str:
        s: dict[str, Any] = {"id": sid, "cert_common_names": [cn]}
        if interfaces:
            s["interfaces"] = interfaces
        subjects.append(s)
        return sid

    def policy(sid: str, own: list[dict[str, Any]]) -> None:
        rules.extend(own)
        policies.append(
            {"id": f"policy-{sid}", "subjects": [sid], "rules": ["declarations-out", *(r["id"] for r in own)]}
        )

    for car in cars:
        out = [keys.frame(car), keys.telemetry(car), keys.telemetry_raw(car)]
        sid = subject(f"agent-{car}", agent_cn(car))
        policy(
            sid,
            [
                _rule(f"{sid}-publish", "ingress", ["put"], out),
                _rule(f"{sid}-subscribe", "ingress", ["declare_subscriber"], [keys.command(car)]),
                _rule(f"{sid}-commands", "egress", ["put"], [keys.command(car)]),
                _rule(f"{sid}-alive", "ingress", ["liveliness_token"], [keys.alive("agent", car)]),
            ],
        )
        sid = subject(f"controller-{car}", controller_cn(car))
        servers_alive = keys.alive_pattern("server")
        policy(
            sid,
            [
                _rule(f"{sid}-publish", "ingress", ["put"], [keys.command(car)]),
                _rule(
                    f"{sid}-subscribe",
                    "ingress",
                    ["declare_subscriber"],
                    [keys.prediction(car), keys.telemetry(car)],
                ),
                _rule(f"{sid}-inputs", "egress", ["put"], [keys.prediction(car), keys.telemetry(car)]),
                _rule(f"{sid}-alive", "ingress", ["liveliness_token"], [keys.alive("controller", car)]),
                _rule(
                    f"{sid}-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [servers_alive]
                ),
                _rule(f"{sid}-servers", "egress", ["liveliness_token", "reply"], [servers_alive]),
            ],
        )
    for name in servers:
        sid = subject(f"server-{name}", server_cn(name))
        frames, preds, predict = keys.all_cars(keys.FRAME), keys.all_cars(keys.PREDICTION), keys.predict_query("*")
        servers_alive = keys.alive_pattern("server")
        policy(
            sid,
            [
                _rule(f"{sid}-subscribe", "ingress", ["declare_subscriber"], [frames]),
                _rule(f"{sid}-frames", "egress", ["put"], [frames]),
                _rule(f"{sid}-publish", "ingress", ["put"], [preds]),
                _rule(f"{sid}-queryable", "ingress", ["declare_queryable", "reply"], [predict]),
                _rule(f"{sid}-queries", "egress", ["query"], [predict]),
                _rule(f"{sid}-alive", "ingress", ["liveliness_token"], [keys.alive("server", name)]),
                # sharding (docs/scale-out.md): each server watches the others' tokens to split the cars
                _rule(
                    f"{sid}-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [servers_alive]
                ),
                _rule(f"{sid}-servers", "egress", ["liveliness_token", "reply"], [servers_alive]),
            ],
        )
    for i, cn in enumerate(observers):
        sid = subject(f"observer-{i}", cn)
        every = [f"{keys.ROOT}/**"]
        policy(
            sid,
            [
                _rule(
                    f"{sid}-subscribe",
                    "ingress",
                    ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
                    every,
                ),
                _rule(f"{sid}-receive", "egress", ["put", "liveliness_token", "reply"], every),
                _rule(f"{sid}-query", "ingress", ["query"], [keys.predict_query("*")]),
            ],
        )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(args: argparse.Namespace) -> dict[str, Any] | None:
    """The router's config from the flags as a dict; None when ``--config`` (zenohd's file) decides."""
    from protocol.errors import UsageError
    from protocol.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings, ensure_ready, tls_args

    acl = None
    if args.cars or args.servers or args.observers:
        acl = deployment_acl(args.cars, args.servers, args.observers)
        if not (args.zenoh_mtls or args.config):
            raise UsageError(
                "--cars/--servers/--observers match certificate names: they need mutual TLS "
                "(--zenoh-mtls with --zenoh-ca/--zenoh-cert/--zenoh-key and tls/ --listen endpoints)"
            )
    if args.config is not None:
        return {"access_control": acl} if acl else None
    from pydantic import ValidationError

    from protocol.settings import describe_validation_error

    try:
        s = ZenohSettings(
            mode="router",
            listen=args.listen or [DEFAULT_ENDPOINT],
            connect=args.connect,
            tls=tls_args(args),
            access_control=acl,
        )
    except ValidationError as exc:
        raise UsageError(f"invalid router options: {describe_validation_error(exc)}") from None
    if not args.print_config:  # printing a config for another host names that host's files
        ensure_ready(s)
    return json.loads(s.to_json5())


def load_config(args: argparse.Namespace):
    """A ``zenoh.Config``: zenohd's JSON5 file (then the flags given on top), or the flags alone."""
    import zenoh

    from protocol.errors import UsageError

    built = router_config(args)
    if args.config is None:
        return zenoh.Config.from_json5(json.dumps(built)), built
    try:
        cfg = zenoh.Config.from_file(str(args.config))
    except Exception as exc:
        raise UsageError(f"{args.config}: not a Zenoh config (zenohd's JSON5 format): {exc}") from None
    cfg.insert_json5("mode", '"router"')
    extra = dict(built or {})
    if args.listen:
        extra["listen"] = {"endpoints": args.listen}
    if args.connect:
        extra["connect"] = {"endpoints": args.connect}
    for key, value in extra.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg, None


def register(subparsers) -> None:
    from protocol.zenoh_config import add_zenoh_arguments

    p = subparsers.add_parser(
        "router",
        help="Zenoh router (zenohd's config format; interchangeable with zenohd)",
        description="Runs a Zenoh router with the Python API. --config reads zenohd's JSON5 config; without it "
        "the flags build one (default: listen on tcp/127.0.0.1:7447 only). --cars/--servers add access control "
        "by certificate common name (mutual TLS). --print-config writes the config for zenohd -c FILE.",
    )
    p.add_argument("--config", type=Path, help="zenohd config file (JSON5); flags given on top override it")
    p.add_argument(
        "--cars", nargs="*", default=[], metavar="CAR", help="car ids allowed in (agent-CAR, controller-CAR)"
    )
    p.add_argument("--servers", nargs="*", default=[], metavar="NAME", help="server names allowed in (server-NAME)")
    p.add_argument("--observers", nargs="*", default=[], metavar="CN", help="read-only certificate names")
    p.add_argument("--print-config", action="store_true", help="print the JSON5 config and exit")
    add_zenoh_arguments(p, default_mode="router")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from protocol.errors import UsageError

    if args.mode != "router":
        raise UsageError("deepracing router always runs in router mode (drop --mode)")
    if args.print_config:
        built = router_config(args)
        if built is None:
            raise UsageError("--print-config prints what the flags build; with --config the file is the config")
        print(json.dumps(built, indent=2))
        return 0
    import zenoh

    cfg, built = load_config(args)
    try:
        session = zenoh.open(cfg)
    except Exception as exc:
        raise UsageError(f"cannot start the router: {exc}") from None
    listen = built["listen"]["endpoints"] if built else cfg.get_json("listen/endpoints")
    acl = "on" if json.loads(cfg.get_json("access_control/enabled") or "false") else "off"
    print(f"deepracing router {session.info.zid()}: listening on {listen}; access control {acl}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    print("deepracing router: stopped", file=sys.stderr, flush=True)
    return 0
