"""`lfi credentials` (and `lfi up`, before it starts anything): a run's users, access-control list and TLS certificates, made once.

`make_secrets` writes the secrets folder of `common.credentials` for a run: a user with
a random password for each role and each actor named, the dictionary and the ACL the
routers read (both remade from the users present, so adding an actor is running it
again), a certificate authority of the run's own, and the certificate of the router
that listens on TLS, valid for localhost, this host's name and the ``tls_names`` given.
Nothing that exists is replaced: a run keeps its passwords and CA across restarts.
`write_bundle` copies out what another host needs to run some of the actors (their
credentials, the mesh router's, an observer's for its launcher, the CA certificate, a
dictionary and ACL of just those users, and the run's weights public key, which
`lfi credentials` makes with the run's signing key pair if the run has none yet), and
nothing more: no CA key, no signing key, no learner or overseer password. Certificates are made with `cryptography` in-process rather than by
running openssl, so that the same code runs wherever the learner does, openssl
installed or not::

    secrets = make_secrets("r1", Path("runs/r1/secrets"), ["car-0", "car-1"], tls_names=["10.0.0.1"])
    write_bundle(secrets, "host-b", ["host-b-0", "host-b-1"], public_key_path(Path("runs/r1")))   # runs/r1/secrets/bundles/host-b/
    lfi credentials --run r1 host-b-0 host-b-1 --bundle host-b --tls-name learner.lan
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import secrets as random_secrets
import shutil
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import typer

from common import acl, keys
from common.credentials import SECRETS_NAME, Credentials, CredentialsError, Secrets, private_dir, router_common_name, write_private

CERT_DAYS = 365
LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")
"""Always in the router certificate: local clients may use TLS too."""


def make_secrets(run: str, root: Path, actors: list[str] | tuple[str, ...] = (), *, tls_names: list[str] | tuple[str, ...] = ()) -> Secrets:
    """Make or complete ``root`` as ``run``'s secrets folder; see the module docstring."""
    keys.validate_name(run, "run")
    s = Secrets(private_dir(root))
    if s.acl.exists():
        made_for = json.loads(s.acl.read_text()).get("run")
        if made_for not in (None, run):
            raise CredentialsError(f"{root} holds the secrets of run {made_for!r}, not {run!r}")
    if not s.ca_cert.exists():
        _make_ca(s, run)
    ca = s.ca_cert.read_text()
    for user in [*acl.ROLES, *(acl.check_actor_user(a) for a in actors)]:
        if not s.credentials_file(user).exists():
            role = user if user in acl.ROLES else "actor"
            Credentials(run=run, user=user, role=role, password=random_secrets.token_urlsafe(24), ca=ca).dump(s.credentials_file(user))
    if not s.router_cert.exists() or not set(tls_names) <= set(_cert_names(s)):
        _make_router_cert(s, run, tls_names)
    _write_router_files(s, run)
    return s


def _write_router_files(s: Secrets, run: str) -> None:
    """The dictionary and the ACL, from the users the folder holds."""
    users = [Credentials.load(s.credentials_file(u)) for u in s.users()]
    write_private(s.dictionary, "".join(f"{c.user}:{c.password}\n" for c in users).encode())
    actors = [c.user for c in users if c.role == "actor"]
    block = acl.access_control(run, actors, upstream_cn=router_common_name(run))
    write_private(s.acl, json.dumps({"run": run, "access_control": block}, indent=1).encode())


def write_bundle(s: Secrets, name: str, actors: list[str] | tuple[str, ...], weights_key: Path) -> Path:
    """``<secrets>/bundles/<name>/``: what a host running ``actors`` needs (its router, launcher and the
    run's weights public key ``weights_key`` included), as a secrets folder."""
    keys.validate_name(name, "bundle name")
    run = Credentials.load(s.credentials_file(acl.ROUTER)).run
    if not weights_key.is_file():
        raise CredentialsError(f"no weights public key at {weights_key}: the bundle's actors would refuse every weights message")
    out = Secrets(s.root / "bundles" / name)
    if out.root.exists():
        shutil.rmtree(out.root)
    private_dir(out.root.parent)
    private_dir(out.root)
    for user in [acl.ROUTER, acl.MONITOR, *actors]:
        if not s.credentials_file(user).exists():
            raise CredentialsError(f"no user {user!r} in {s.root}: add it first (`lfi credentials --run {run} {user}`)")
        Credentials.load(s.credentials_file(user)).dump(out.credentials_file(user))
    write_private(out.ca_cert, s.ca_cert.read_bytes())
    write_private(out.weights_key, weights_key.read_bytes())
    _write_router_files(out, run)
    return out.root


# -- certificates --------------------------------------------------------------------------------


def _make_ca(s: Secrets, run: str) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"lfi CA {run}")])
    cert = (
        _builder(name, name, key.public_key(), CERT_DAYS * 5)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(cert_sign=True), critical=True)
        .sign(key, hashes.SHA256())
    )
    write_private(s.ca_key, _pem_key(key))
    write_private(s.ca_cert, _pem_cert(cert))


def _make_router_cert(s: Secrets, run: str, tls_names: list[str] | tuple[str, ...]) -> None:
    """The listening router's certificate, signed by the run's CA; valid for localhost, this host's name and ``tls_names``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if not s.ca_key.exists():
        raise CredentialsError(f"{s.root} has no CA key: router certificates are made where the run's secrets were (the learner's host)")
    ca_key = serialization.load_pem_private_key(s.ca_key.read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate(s.ca_cert.read_bytes())
    names = dict.fromkeys([*LOCAL_NAMES, socket.gethostname(), *tls_names, *_cert_names(s)])
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        _builder(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, router_common_name(run))]), ca.subject, key.public_key(), CERT_DAYS)
        .add_extension(x509.SubjectAlternativeName([_general_name(n) for n in names]), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(cert_sign=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    write_private(s.router_key, _pem_key(key))
    write_private(s.router_cert, _pem_cert(cert))


def _cert_names(s: Secrets) -> list[str]:
    """The names the router certificate holds now (a new certificate keeps them)."""
    from cryptography import x509

    if not s.router_cert.exists():
        return []
    san = x509.load_pem_x509_certificate(s.router_cert.read_bytes()).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return [str(v) for v in (*san.get_values_for_type(x509.DNSName), *san.get_values_for_type(x509.IPAddress))]


def _builder(subject, issuer, public_key, days: int):
    from cryptography import x509

    now = datetime.datetime.now(datetime.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
    )


def _key_usage(cert_sign: bool):
    from cryptography import x509

    return x509.KeyUsage(
        digital_signature=not cert_sign,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=cert_sign,
        crl_sign=cert_sign,
        encipher_only=False,
        decipher_only=False,
    )


def _general_name(name: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


# -- the command ---------------------------------------------------------------------------------


@dataclass
class CredentialsSettings:
    """The run whose secrets `lfi credentials` makes or completes."""

    run: str | None = None
    """The run (its secrets go to <runs-dir>/<run>/secrets/); required."""
    runs_dir: str = "runs"
    """Where runs live."""
    tls_name: list[str] = field(default_factory=list)
    """A name or address other hosts reach this host's router by, e.g. learner.lan or 10.0.0.1 (repeatable); the router certificate is remade to hold it."""
    bundle: str | None = None
    """Also write <secrets>/bundles/<bundle>/: what a host running the actors named needs, the weights public key included (copy it there with scp -rp)."""

    def __post_init__(self):
        if self.run is not None:
            keys.validate_name(self.run, "run")


def credentials_command(
    settings: CredentialsSettings,
    actors: Annotated[list[str] | None, typer.Argument(help="Actor ids to make users for (each its own), e.g. truck-1.", show_default=False)] = None,
) -> None:
    """Make or complete a run's secrets (a user per role and per actor, the routers' dictionary and ACL, the CA and router certificate) and signing key pair.

    Run it on the learner's host before its router starts (a router reads its users when it starts: restart it after adding one).
    """
    if settings.run is None:
        typer.echo("error: name the run: --run NAME", err=True)
        raise typer.Exit(2)
    from common.signing import SigningKeyError, ensure_key_pair

    run_dir = Path(settings.runs_dir) / settings.run
    try:
        s = make_secrets(settings.run, run_dir / SECRETS_NAME, actors or [], tls_names=settings.tls_name)
        _, public = ensure_key_pair(run_dir)  # the learner signs with it when it starts; the bundle carries its public half
        bundle = write_bundle(s, settings.bundle, actors or [], public) if settings.bundle is not None else None
    except (CredentialsError, SigningKeyError, keys.KeyNameError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"secrets of run {settings.run}: {s.root} (users: {', '.join(s.users())}); weights public key: {public}")
    for actor in actors or []:
        typer.echo(f"  {actor}: {s.credentials_file(actor)}")
    if bundle is not None:
        typer.echo(f"bundle for another host: {bundle} (copy with `scp -rp`; its router: lfi router --secrets DIR --connect tls/THIS_HOST:7448)")
