"""What one process of a run needs to speak for itself: its identity, its Ed25519 private key, and its Zenoh
user and password in the run (the router refuses clients without a login of the run).

Each process has a Zenoh login of its own (``new_zenoh_login``), so the router knows who publishes. The launcher
writes one credentials document per process into a private runtime folder (0700, files 0600
from their first byte, removed when the run ends) and hands each process its own through an inherited
file descriptor (``--secrets-fd``): no process sees another's key, and no key is in the run's output
folder. A process restarted by hand (``vogs-cp agent --rejoin``) reads its file (``--secrets-file``).
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import asdict, dataclass
from pathlib import Path

from vogs_cp.protocol import keys
from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.messages import check_agent_id
from vogs_cp.protocol.signing import Signer, generate_keypair, write_private

SCHEMA = 1


@dataclass(frozen=True)
class Credentials:
    identity: str  # an agent id, or the launcher's or broker's (protocol.names)
    private_key_hex: str  # 32 raw Ed25519 bytes
    zenoh_user: str
    zenoh_password: str

    def __post_init__(self) -> None:
        check_agent_id("credentials identity", self.identity)

    def __repr__(self) -> str:  # never print a key
        return f"Credentials({self.identity!r}, zenoh user {self.zenoh_user!r})"

    @property
    def signer(self) -> Signer:
        return Signer(self.identity, bytes.fromhex(self.private_key_hex))

    @property
    def zenoh_auth(self) -> tuple[str, str]:
        return self.zenoh_user, self.zenoh_password

    def to_json(self) -> str:
        return json.dumps({"schema": SCHEMA, **asdict(self)})

    @staticmethod
    def from_json(text: str, *, where: str) -> Credentials:
        try:
            doc = json.loads(text)
            if doc.pop("schema") != SCHEMA:
                raise ValueError(f"schema is not {SCHEMA}")
            creds = Credentials(**doc)
            bytes.fromhex(creds.private_key_hex)
            return creds
        except (ValueError, TypeError, KeyError, AttributeError) as exc:
            raise ProtocolError(reason="credentials", message=f"{where}: not vogs-cp credentials ({exc})") from None


def new_credentials(identity: str, *, zenoh_user: str, zenoh_password: str) -> Credentials:
    private, _ = generate_keypair()
    return Credentials(identity, Signer(identity, private).private_bytes().hex(), zenoh_user, zenoh_password)


def new_zenoh_login(run_id: str, identity: str) -> tuple[str, str]:
    """One identity's Zenoh user in a run (``keys.login_user``) and a fresh random password of its own: the
    router's access control lets each login publish only on its identity's keys."""
    return keys.login_user(run=run_id, identity=identity), secrets.token_urlsafe(24)


def write_credentials(path: Path, creds: Credentials) -> Path:
    write_private(path, creds.to_json() + "\n")
    return path


def read_credentials(*, fd: int | None = None, path: str | Path | None = None) -> Credentials:
    """From an inherited file descriptor (read whole, then closed) or a file."""
    if (fd is None) == (path is None):
        raise ValueError("give exactly one of fd and path")
    try:
        if fd is not None:
            with os.fdopen(fd, "r") as handle:
                return Credentials.from_json(handle.read(), where=f"file descriptor {fd}")
        return Credentials.from_json(Path(path).read_text(), where=str(path))
    except OSError as exc:
        where = f"file descriptor {fd}" if fd is not None else str(path)
        raise ProtocolError(reason="credentials", message=f"cannot read credentials from {where}: {exc}") from None


def pipe_with(text: str) -> int:
    """A pipe holding ``text`` (small: it fits the pipe's buffer), closed for writing -> its read end, to
    hand to one child with ``pass_fds``."""
    read_end, write_end = os.pipe()
    try:
        os.write(write_end, text.encode())
    finally:
        os.close(write_end)
    return read_end
