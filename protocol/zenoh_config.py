"""Zenoh session settings shared by every role (built here as JSON so protocol needs no zenoh import).

Defaults suit one machine: peer mode, explicit endpoints, multicast scouting off. A role does
``zenoh.open(zenoh.Config.from_json5(settings.to_json5()))``.

A role listens only where it was told (``listen``), nowhere otherwise: Zenoh's own default is a
random port on every interface, which gossip then advertises so that peers link straight to each
other around the router an operator configured (and around its access control). TLS settings
(``tls``) and Zenoh's access control (``access_control``, normally only on the router) go into the
same config; see docs/deployment.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# How long a silent link lives (Zenoh's default: 10 s). A cut link that outlives its lease is closed
# and the client reconnects (``connect.retry``) as soon as the network is back; one that does not
# waits for TCP's retransmission backoff, which after a 3 s cut resumed driving 1.55–1.6 s after the
# link came back (tests/launcher/test_multihost_netns.py; docs/deployment.md). Each side judges the
# other by the lease the other announces: a zenohd-format router file sets it too (deploy/router.json5).
LEASE_MS = 1000
KEEP_ALIVES_PER_LEASE = 4
RETRY_MAX_MS = 250  # reconnect attempts at most this far apart (they fail at once while the route is down)
# how long a peer that runs as a client (it listens nowhere) waits for its hub when it opens
HUB_WAIT_MS = 30_000

_HOST_PORT = ("tcp", "udp", "quic", "tls", "ws")
_PROTOCOLS = (*_HOST_PORT, "unixsock-stream")


def split_endpoint(ep: str) -> tuple[str, str, int | None]:
    """``PROTOCOL/HOST:PORT[?meta][#config]`` → (protocol, host, port); ValueError naming what is wrong.

    Zenoh only says "invalid socket address" deep inside the session open, after a server has
    spent seconds loading its model; checking the syntax here makes it a one-line error up front.
    """
    example = "e.g. tcp/127.0.0.1:7447"
    proto, sep, addr = ep.partition("/")
    if not sep or proto not in _PROTOCOLS:
        raise ValueError(
            f"endpoint {ep!r} is not PROTOCOL/ADDRESS with PROTOCOL one of {', '.join(_PROTOCOLS)} ({example})"
        )
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    if not addr:
        raise ValueError(f"endpoint {ep!r} has no address ({example})")
    if proto not in _HOST_PORT:
        return proto, addr, None
    host, colon, port = addr.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"endpoint {ep!r} needs HOST:PORT with PORT in 0–65535 ({example})")
    return proto, host, int(port)


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or name from an endpoint or --http-host) is this machine only."""
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # another host name: it may resolve to anything


def beyond_loopback(endpoints: list[str]) -> list[str]:
    """The endpoints that reach past this machine (unix sockets do not)."""
    out = []
    for ep in endpoints:
        _proto, host, port = split_endpoint(ep)
        if port is not None and not is_loopback(host):
            out.append(ep)
    return out


def endpoint_arg(text: str) -> str:
    """argparse ``type=`` for --connect/--listen: a bad endpoint is an error naming the flag."""
    import argparse

    try:
        split_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def missing_tls_files(tls: ZenohTls | None) -> list[str]:
    """``"tls.ca /path"`` for each configured TLS file that is not there: Zenoh itself would only time out."""
    if tls is None:
        return []
    return [
        f"tls.{name} {path}"
        for name in ("ca", "cert", "key")
        if (path := getattr(tls, name)) and not Path(path).is_file()
    ]


def ensure_ready(settings: ZenohSettings, what: str = "--listen") -> None:
    """Before a role's slow start-up: its TLS files exist (else Zenoh waits out the connect timeout and
    reports a timeout) and its TCP listen ports are free; UsageError naming the file or port otherwise."""
    from protocol.errors import UsageError

    if missing := missing_tls_files(settings.tls):
        raise UsageError(f"TLS file not found: {', '.join(missing)} (--zenoh-ca/--zenoh-cert/--zenoh-key)")
    ensure_listen_free(settings, what)


def ensure_listen_free(settings: ZenohSettings, what: str = "--listen") -> None:
    """UsageError when a TCP listen endpoint's port is taken, checked before a role's slow start-up."""
    from protocol.argtypes import ensure_tcp_port_free

    for ep in settings.listen:
        proto, host, port = split_endpoint(ep)
        if proto in ("tcp", "tls", "ws") and port:
            ensure_tcp_port_free(host, port, f"{what} {ep}", "pass another --listen endpoint (port 0 = any free port)")


class ZenohTls(BaseModel):
    """One role's TLS files (PEM): the CA that signs every host, and this host's certificate and key.

    The same certificate serves when this role listens (``tls/`` listen endpoints) and, under mutual
    TLS, when it connects; under mTLS the certificate's common name is what the router's access
    control matches (``deepracing certs`` names them ``agent-<car>``, ``controller-<car>``, ...).
    """

    model_config = ConfigDict(extra="forbid")

    ca: Path | None = Field(default=None, description="CA certificate that the other side's certificate must chain to")
    cert: Path | None = Field(default=None, description="this host's certificate (PEM)")
    key: Path | None = Field(default=None, description="this host's private key (PEM)")
    mtls: bool = Field(default=False, description="mutual TLS: both sides present a certificate signed by the CA")
    verify_name: bool = Field(default=True, description="check that the listener's certificate names the host dialled")

    @model_validator(mode="after")
    def _complete(self) -> ZenohTls:
        if (self.cert is None) != (self.key is None):
            raise ValueError("tls.cert and tls.key go together (this host's certificate and its private key)")
        if self.mtls and (self.ca is None or self.cert is None):
            raise ValueError("mutual TLS needs tls.ca, tls.cert and tls.key (make them with `deepracing certs`)")
        return self

    def to_config(self) -> dict[str, Any]:
        """``transport.link.tls`` of a Zenoh 1.x config."""
        cfg: dict[str, Any] = {"enable_mtls": self.mtls, "verify_name_on_connect": self.verify_name}
        if self.ca is not None:
            cfg["root_ca_certificate"] = str(self.ca)
        if self.cert is not None:
            cfg["listen_certificate"] = cfg["connect_certificate"] = str(self.cert)
            cfg["listen_private_key"] = cfg["connect_private_key"] = str(self.key)
        return cfg


class ZenohSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/10.0.0.2:7447")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/0.0.0.0:7447")
    multicast_scouting: bool = False
    connect_timeout_ms: int = Field(default=2000, ge=-1, description="-1: wait forever for the first connection")
    shared_memory: bool = True
    lease_ms: int = Field(
        default=LEASE_MS,
        ge=200,
        description="a link silent this long is dead: closed, then reconnected when the network returns",
    )
    tls: ZenohTls | None = Field(default=None, description="certificates for tls/ endpoints (and mutual TLS)")
    access_control: dict[str, Any] | None = Field(
        default=None, description="Zenoh's access_control section as is (normally only on the router)"
    )

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, eps: list[str]) -> list[str]:
        for ep in eps:
            split_endpoint(ep)
        return eps

    @model_validator(mode="after")
    def _tls_files(self) -> ZenohSettings:
        if any(ep.startswith("tls/") for ep in self.listen) and (self.tls is None or self.tls.cert is None):
            raise ValueError("a tls/ listen endpoint needs tls.cert and tls.key (make them with `deepracing certs`)")
        return self

    @property
    def effective_mode(self) -> str:
        """The mode Zenoh runs: a peer that listens nowhere but connects somewhere runs as a client.

        Peers route nothing for other peers: two peers that only reach each other through a router
        (or a peer server) exchange no data unless they link directly, and with no listener they
        cannot. As a client of the endpoint it connects to, such a role is served by that hub. Unlike
        a peer, a client needs its hub when it opens, so it waits for it (``HUB_WAIT_MS`` at least,
        where a peer would have gone on and retried in the background); it reconnects when the hub
        restarts.
        """
        if self.mode == "peer" and not self.listen and self.connect:
            return "client"
        return self.mode

    def to_json5(self, connect_timeout_ms: int | None = None) -> str:
        """The Zenoh config; ``connect_timeout_ms`` overrides how long opening waits for the endpoints
        (a session renewal retries on its own, and must not block a shutdown for ``HUB_WAIT_MS``)."""
        cfg: dict = {
            "mode": self.effective_mode,
            "scouting": {"multicast": {"enabled": self.multicast_scouting}},
            "transport": {"shared_memory": {"enabled": self.shared_memory}},
        }
        if self.connect:
            timeout = self.connect_timeout_ms
            if self.mode == "peer" and self.effective_mode == "client" and timeout != -1:
                timeout = max(timeout, HUB_WAIT_MS)
            if connect_timeout_ms is not None:
                timeout = connect_timeout_ms
            cfg["connect"] = {"endpoints": self.connect, "timeout_ms": timeout}
            # keep retrying a lost peer quickly so a restarted server is found again
            cfg["connect"]["retry"] = {
                "period_init_ms": 100,
                "period_max_ms": RETRY_MAX_MS,
                "period_increase_factor": 2,
            }
        # always explicit: an absent list means Zenoh's default, a random port on every interface
        cfg["listen"] = {"endpoints": self.listen}
        cfg["transport"]["link"] = {"tx": {"lease": self.lease_ms, "keep_alive": KEEP_ALIVES_PER_LEASE}}
        if self.tls is not None:
            cfg["transport"]["link"]["tls"] = self.tls.to_config()
        if self.access_control is not None:
            cfg["access_control"] = {"enabled": True, **self.access_control}
        return json.dumps(cfg)


def add_zenoh_arguments(parser, default_mode: str = "peer") -> None:  # argparse.ArgumentParser
    """The same --mode/--connect/--listen flags on every role's command."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=default_mode,
        help=f"Zenoh session mode (default {default_mode}; client: only through --connect)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        type=endpoint_arg,
        metavar="ENDPOINT",
        help="endpoint to connect to, repeatable, e.g. tcp/127.0.0.1:7447",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        type=endpoint_arg,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable, e.g. tcp/127.0.0.1:7447 (port 0: any free port)",
    )
    g.add_argument("--multicast-scouting", action="store_true", help="find peers by multicast (off by default)")
    g.add_argument("--zenoh-ca", type=Path, metavar="PEM", help="CA certificate for tls/ endpoints (deepracing certs)")
    g.add_argument("--zenoh-cert", type=Path, metavar="PEM", help="this host's certificate for tls/ endpoints")
    g.add_argument("--zenoh-key", type=Path, metavar="PEM", help="this host's private key for tls/ endpoints")
    g.add_argument(
        "--zenoh-mtls", action="store_true", help="mutual TLS: present --zenoh-cert when connecting, require one"
    )


def settings_if_given(args) -> ZenohSettings | None:
    """The flags' settings when the user gave any Zenoh flag, else None (so a config file decides)."""
    given = args.mode != "peer" or args.connect or args.listen or args.multicast_scouting or tls_args(args)
    return settings_from_args(args) if given else None


def tls_args(args) -> dict[str, Any] | None:
    """The --zenoh-ca/--zenoh-cert/--zenoh-key/--zenoh-mtls flags as ``ZenohTls`` fields; None when none given."""
    tls = {
        k: v
        for k, v in (
            ("ca", getattr(args, "zenoh_ca", None)),
            ("cert", getattr(args, "zenoh_cert", None)),
            ("key", getattr(args, "zenoh_key", None)),
        )
        if v is not None
    }
    if getattr(args, "zenoh_mtls", False):
        tls["mtls"] = True
    return tls or None


def settings_from_args(args) -> ZenohSettings:
    from pydantic import ValidationError

    from protocol.errors import UsageError
    from protocol.settings import describe_validation_error

    try:
        return ZenohSettings(
            mode=args.mode,
            connect=args.connect,
            listen=args.listen,
            multicast_scouting=args.multicast_scouting,
            tls=tls_args(args),
        )
    except ValidationError as exc:
        raise UsageError(f"invalid Zenoh options: {describe_validation_error(exc)}") from None
