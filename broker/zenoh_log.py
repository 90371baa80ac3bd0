"""The logins the broker's router refused, counted and written in the broker's log.

zenoh-python has no event for a refused login: a failed handshake opens no transport, so
``SessionInfo.declare_transport_events_listener`` never hears of it. The router only logs it, through Rust's
``tracing``, at debug level of ``zenoh_transport::unicast::establishment::accept``, on the process's standard
output and without the client's address or user name, e.g.
``... zenoh_transport::unicast::establishment::accept: UsrPwd extension - Recv OpenSyn. Invalid password. at ...``.

``watch_refused_logins`` switches that one target on (``zenoh.init_log_from_env_or``, once per process; a
``RUST_LOG`` in the environment decides instead), reads the process's standard output through a pipe, and hands
each refusal's reason (``REASONS``) to a callback; every other line goes on to the real standard output
unchanged. Only ``vogs-cp broker`` (a process of its own) calls it, never a library user of ``Broker``.
"""

from __future__ import annotations

import logging
import os
import re
import threading
from collections.abc import Callable

import zenoh

log = logging.getLogger(__name__)

ACCEPT_TARGET = "zenoh_transport::unicast::establishment::accept"
LOG_FILTER = f"off,{ACCEPT_TARGET}=debug"
# the router's words for a refused usrpwd login -> the reason counted ("dropped/login/<reason>")
REASONS = {"Invalid password": "password", "Invalid user": "user", "Expected extension": "no_login"}
_REFUSAL = re.compile(r"UsrPwd extension - Recv \w+\.\s*(?P<why>[^.]*)\.")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def refusal_reason(line: str) -> str | None:
    """The reason of a refused login the router's log line tells (``REASONS``, else ``other``); None when
    the line tells none."""
    match = _REFUSAL.search(_ANSI.sub("", line))
    if match is None:
        return None
    return REASONS.get(match["why"].strip(), "other")


def watch_refused_logins(on_refused: Callable[[str], None]) -> bool:
    """Count the router's refused logins from its own log (see the module): ``on_refused(reason)`` runs on a
    reader thread for each. False (and nothing changed) when Zenoh's log was set up before in this process."""
    os.environ.setdefault("NO_COLOR", "1")  # tracing's colours would land in the log file
    read_end, write_end = os.pipe()
    real_stdout = os.dup(1)
    os.dup2(write_end, 1)  # Zenoh's tracing writes to fd 1; so does Python's sys.stdout, passed on below
    os.close(write_end)
    try:
        zenoh.init_log_from_env_or(LOG_FILTER)
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own error when a logger is already installed
        os.dup2(real_stdout, 1)
        os.close(real_stdout)
        os.close(read_end)
        log.warning("Zenoh's log could not be set up (%s): refused logins are not counted", exc)
        return False
    threading.Thread(target=_read, args=(read_end, real_stdout, on_refused), name="zenoh-log",
                     daemon=True).start()
    return True


def _read(read_end: int, real_stdout: int, on_refused: Callable[[str], None]) -> None:
    """Never stops before the pipe closes: a reader that died would leave Zenoh blocked on a full pipe."""
    with os.fdopen(read_end, "rb", buffering=0) as pipe, os.fdopen(real_stdout, "wb", buffering=0) as out:
        pending = b""
        while chunk := pipe.read(65536):
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for raw in lines:
                try:
                    _pass_on(raw, out, on_refused)
                except Exception:  # noqa: BLE001 - one bad line must not stop the reader
                    log.debug("a line of Zenoh's log could not be handled", exc_info=True)
        if pending:
            out.write(pending)


def _pass_on(raw: bytes, out, on_refused: Callable[[str], None]) -> None:
    line = raw.decode(errors="replace")
    reason = refusal_reason(line) if ACCEPT_TARGET in line else None
    if reason is not None:
        on_refused(reason)
    elif ACCEPT_TARGET in line and " DEBUG " in _ANSI.sub("", line):
        log.debug("zenoh: %s", _ANSI.sub("", line).strip())  # an accepted link: not worth the log at INFO
    else:
        out.write(raw + b"\n")
