"""A run's secrets on disk, and how a session logs in with them: credentials files and the secrets folder.

This module owns the layout that `lfi credentials` and `lfi up` write
(`services/lab/launcher/credentials.py`) and that the services read: a folder
``runs/<run>/secrets/`` (mode 0700; every file 0600) holding

- ``users/<user>.json``: one credentials file per user (the roles of `common.acl.ROLES`
  and each actor under its id): run, user, role, password and the run's CA certificate;
- ``users.txt``: Zenoh's user/password dictionary (``user:password`` lines), read by the routers;
- ``acl.json``: the routers' `access_control` block (`common.acl.access_control`);
- ``ca.pem`` / ``ca.key``: the run's own certificate authority; ``router.pem`` / ``router.key``:
  the certificate of the router that listens on TLS for other hosts;
- in a bundle for another host only, ``weights.pub``: a copy of the run's weights public
  key (``runs/<run>/signing/weights.pub``, `common.signing`), which its actors verify
  the learner's weights with.

A process logs in with one credentials file (`BusSettings.credentials`, the
``--credentials`` option of every command): `apply_credentials` writes its user and
password into the Zenoh config (transport/auth/usrpwd) and the CA as the root that TLS
links are checked against. A file that others may read is refused, as ssh refuses a key::

    creds = Credentials.load("runs/r1/secrets/users/car-0.json")
    apply_credentials(conf, creds)
    Secrets(Path("runs/r1/secrets")).credentials_file("learner")
"""

from __future__ import annotations

import base64
import json
import os
import stat
from dataclasses import asdict, dataclass
from pathlib import Path

import zenoh

SECRETS_NAME = "secrets"
"""The folder of a run's secrets, under ``runs/<run>/``."""
KIND = "lfi-credentials"


class CredentialsError(ValueError):
    """A credentials file or secrets folder that cannot be used; the message names the file."""


def router_common_name(run: str) -> str:
    """The common name of the run's router certificate: how another router of the run recognises it (`common.acl`)."""
    return f"lfi router {run}"


@dataclass(frozen=True)
class Credentials:
    """Who a process is on a run's bus: its Zenoh user and password, its role, and the run's CA (PEM)."""

    run: str
    user: str
    role: str
    password: str
    ca: str

    @classmethod
    def load(cls, path: str | os.PathLike) -> Credentials:
        """Read a credentials file, refusing one that others may read or that is not one of ours."""
        path = Path(path)
        if not path.is_file():
            raise CredentialsError(f"credentials file {path} does not exist (make it with `lfi credentials --run RUN`)")
        check_private(path)
        try:
            data = json.loads(path.read_text())
            if data.pop("kind", None) != KIND:
                raise ValueError(f"not an {KIND} file")
            creds = cls(**data)
        except (ValueError, TypeError) as e:
            raise CredentialsError(f"credentials file {path}: {e}") from None
        if not all(isinstance(v, str) and v for v in asdict(creds).values()):
            raise CredentialsError(f"credentials file {path}: every field must be a non-empty string")
        return creds

    def dump(self, path: str | os.PathLike) -> None:
        write_private(Path(path), json.dumps({"kind": KIND, **asdict(self)}, indent=1).encode())


def apply_credentials(conf: zenoh.Config, creds: Credentials) -> None:
    """Log in as ``creds``: Zenoh user/password authentication, and TLS links checked against the run's CA."""
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps(creds.user))
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps(creds.password))
    conf.insert_json5("transport/link/tls/root_ca_certificate_base64", json.dumps(base64.b64encode(creds.ca.encode()).decode()))


@dataclass(frozen=True)
class Secrets:
    """The paths of one secrets folder (the run's, or the part of it handed to another host)."""

    root: Path

    @property
    def dictionary(self) -> Path:
        return self.root / "users.txt"

    @property
    def acl(self) -> Path:
        return self.root / "acl.json"

    @property
    def ca_cert(self) -> Path:
        return self.root / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.root / "ca.key"

    @property
    def router_cert(self) -> Path:
        return self.root / "router.pem"

    @property
    def router_key(self) -> Path:
        return self.root / "router.key"

    @property
    def weights_key(self) -> Path:
        """A bundle's copy of the run's weights public key (`common.signing.public_key_path` on the learner's host)."""
        return self.root / "weights.pub"

    def credentials_file(self, user: str) -> Path:
        return self.root / "users" / f"{user}.json"

    def users(self) -> list[str]:
        """The users this folder holds a credentials file for."""
        folder = self.root / "users"
        return sorted(p.stem for p in folder.glob("*.json")) if folder.is_dir() else []

    def check(self) -> Secrets:
        """This folder, if a router can run on it (a dictionary, an ACL, the CA, owner-only rights); else `CredentialsError`."""
        if not self.root.is_dir():
            raise CredentialsError(f"secrets folder {self.root} does not exist (make it with `lfi credentials --run RUN`)")
        check_private(self.root)
        for path in (self.dictionary, self.acl, self.ca_cert):
            if not path.is_file():
                raise CredentialsError(f"secrets folder {self.root} has no {path.name} (remake it with `lfi credentials --run RUN`)")
            check_private(path)
        return self


def check_private(path: Path) -> None:
    """Refuse a file or folder that its group or others may read, or that another user owns."""
    st = path.stat()
    if st.st_mode & 0o077:
        raise CredentialsError(f"{path} may be read by others (mode {stat.S_IMODE(st.st_mode):04o}); `chmod go-rwx {path}`")
    if st.st_uid != os.getuid():
        raise CredentialsError(f"{path} belongs to another user (uid {st.st_uid})")


def private_dir(path: Path) -> Path:
    """Make ``path`` (and its parents) and give it owner-only rights (0700)."""
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(0o700)
    return path


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with owner-only rights (0600) from the first byte, and fsync it."""
    private_dir(path.parent)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # O_CREAT's mode is masked by the umask, and an old tmp may have kept its own
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
