"""The Zenoh configuration every process of a run builds the same way, and opening it.

Options in the zenoh-examples style: ``add_config_arguments(parser)`` adds
``--connect``, ``--listen``, ``--zenoh-config`` and ``--connect-timeout``;
``config_from_args(args)`` turns them into a ``zenoh.Config``. A process is a peer and
multicast scouting is off unless the config file says otherwise; gossip scouting (on
by default) lets the peers that connect to the world find each other and link up
directly, which they must: peers do not relay for each other (DESIGN.md section 8).

A user and password for Zenoh's authentication come from the environment
(``CSLAM_ZENOH_USER``, ``CSLAM_ZENOH_PASSWORD``), not the command line.

Every ``--connect`` endpoint must answer within ``--connect-timeout`` seconds, else
``open_session`` raises ``SessionError`` with a one-line reason instead of waiting
forever.

Zenoh (1.10) closes a lost TCP link on one of its receive threads, with the socket's
SO_LINGER of 10 s: on a link that is cut, not closed by its peer, that thread is stuck
until the link is back or the 10 s are over. With Zenoh's default of two receive
threads, a process that loses two links at once reads none of the others meanwhile,
and a peer that links up again in that time may stay half-linked (no declarations,
no data) for good. So ``open_session`` gives each process ``RX_THREADS`` of them,
unless ``ZENOH_RUNTIME`` is set already.

Zenoh logs nothing unless ``RUST_LOG`` is set (e.g. ``RUST_LOG=warn``); then it logs as
that says, to standard output (Zenoh's choice).
"""

from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path
from typing import Any

import zenoh

DEFAULT_CONNECT_TIMEOUT_S = 5.0
# User/password authentication (``transport/auth/usrpwd``), kept off the command line.
USER_ENV, PASSWORD_ENV = "CSLAM_ZENOH_USER", "CSLAM_ZENOH_PASSWORD"
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")
# Zenoh's receive threads: one for each link a process may lose at once (up to 15, each
# tying one up for up to 10 s) and one to go on reading the others. Zenoh reads the
# variable when it starts in the process (its first session).
RX_THREADS = 16
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
ZENOH_RUNTIME = f"(rx: (worker_threads: {RX_THREADS}))"
RUST_LOG_ENV = "RUST_LOG"  # Zenoh's log filter (tracing's), e.g. "warn"


class SessionError(Exception):
    """Zenoh could not be set up or reached; ``str(err)`` is one line for the user."""


def zenoh_reason(err: BaseException) -> str:
    """A Zenoh error as one line, without the Rust source location."""
    text = _RUST_LOCATION.sub("", str(err))
    return " ".join(text.split()) or type(err).__name__


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh options shared by every process."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--connect", "-e", metavar="ENDPOINT", action="append", default=[],
                       help="endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    group.add_argument("--listen", "-l", metavar="ENDPOINT", action="append", default=[],
                       help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    group.add_argument("--zenoh-config", metavar="FILE", type=Path,
                       help="a Zenoh JSON5 configuration file; --connect and --listen "
                       "replace its endpoints")
    group.add_argument("--connect-timeout", metavar="S", type=float,
                       default=DEFAULT_CONNECT_TIMEOUT_S,
                       help="give up when a --connect endpoint does not answer within S "
                            f"seconds (default: {DEFAULT_CONNECT_TIMEOUT_S:g})")


def _get(config: zenoh.Config, key: str) -> Any:
    """A configuration value (``Config.get_json`` gives it as JSON text)."""
    return json.loads(config.get_json(key))


def _unset(config: zenoh.Config, key: str) -> bool:
    return _get(config, key) is None


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        raise SessionError(f"zenoh {key}: {zenoh_reason(err)}") from None


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The Zenoh configuration of ``args`` (see the module docstring)."""
    return build_config(args.connect, args.listen, args.zenoh_config, args.connect_timeout)


def build_config(connect: list[str], listen: list[str], file: Path | None = None,
                 connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S) -> zenoh.Config:
    """A peer's configuration: ``file`` (if any), then the endpoints given."""
    if connect_timeout_s <= 0:
        raise SessionError(f"--connect-timeout must be > 0, got {connect_timeout_s:g}")
    try:
        config = zenoh.Config.from_file(str(file)) if file is not None else zenoh.Config()
    except zenoh.ZError as err:
        raise SessionError(f"zenoh config {file}: {zenoh_reason(err)}") from None
    user, password = os.environ.get(USER_ENV), os.environ.get(PASSWORD_ENV)
    if user or password:
        if not (user and password):
            raise SessionError(f"set both {USER_ENV} and {PASSWORD_ENV}, or neither")
        _insert(config, "transport/auth/usrpwd/user", user)
        _insert(config, "transport/auth/usrpwd/password", password)
    if _unset(config, "mode"):
        _insert(config, "mode", "peer")
    if _unset(config, "scouting/multicast/enabled"):
        _insert(config, "scouting/multicast/enabled", False)
    if connect:
        _insert(config, "connect/endpoints", list(connect))
    if listen:
        _insert(config, "listen/endpoints", list(listen))
    if _get(config, "connect/endpoints"):
        if _unset(config, "connect/exit_on_failure"):
            _insert(config, "connect/exit_on_failure", True)
        if _unset(config, "connect/timeout_ms"):
            _insert(config, "connect/timeout_ms", round(connect_timeout_s * 1000))
    return config


def connect_in_background(config: zenoh.Config, period_s: float = 0.1) -> None:
    """Let ``open_session`` return while the ``connect`` endpoints do not answer yet
    (for a process started before the one it connects to): they are tried again every
    ``period_s`` seconds until they do. Nor does it wait to scout for peers first."""
    period_ms = max(1, round(period_s * 1000))
    if _unset(config, "scouting/delay"):
        _insert(config, "scouting/delay", 0)
    _insert(config, "connect/exit_on_failure", False)
    _insert(config, "connect/retry", {"period_init_ms": period_ms, "period_max_ms": period_ms,
                                      "period_increase_factor": 1.0})


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a session; raise ``SessionError`` if an endpoint cannot be reached or used."""
    os.environ.setdefault(ZENOH_RUNTIME_ENV, ZENOH_RUNTIME)
    if os.environ.get(RUST_LOG_ENV):
        zenoh.try_init_log_from_env()
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        endpoints = ", ".join(_get(config, "connect/endpoints") or []) or "-"
        reason = zenoh_reason(err)
        if "Unable to connect" in reason:
            timeout = (_get(config, "connect/timeout_ms") or 0) / 1000
            auth = "" if _unset(config, "transport/auth/usrpwd/user") else \
                " and does it accept the user " + str(_get(config, "transport/auth/usrpwd/user"))
            raise SessionError(f"cannot connect to {endpoints}: no answer within "
                               f"{timeout:g} s (is the world running and listening there"
                               f"{auth}?)") from None
        raise SessionError(f"cannot open a zenoh session: {reason}") from None
