"""`fieldloc certs`: a development certificate authority and one certificate per identity (the service, each robot,
a viewer), each identity's folder ready to copy to its machine as `certs/` (configs/zenoh/*-tls.json5, *-mtls.json5
read certs/ca.pem, certs/cert.pem, certs/key.pem)."""

import datetime
import ipaddress
import os
from pathlib import Path
from typing import Sequence

from fieldloc.matching.atomic import atomic_write
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.extras import require
from fieldloc.service.transport.codecs import check_robot_id

SERVICE, VIEWER = "service", "viewer"  # the common names of the service's and the viewer's certificates


def robot_ids(text: str) -> list[str]:
    """`--robots r1,r2` as a list of distinct, valid robot ids that are not the service's or the viewer's name."""
    robots = [r.strip() for r in text.split(",")]
    if not text.strip() or len(set(robots)) != len(robots):
        raise FieldlocError(Code.ROBOT_ID_INVALID, f"--robots {text!r}: expected distinct ids, e.g. r1,r2")
    for r in robots:
        check_robot_id(r)
        if r in (SERVICE, VIEWER):
            raise FieldlocError(Code.ROBOT_ID_INVALID, f"robot id {r!r}: {SERVICE} and {VIEWER} name other identities")
    return robots


def _write(path: Path, data: bytes, mode: int) -> None:
    with atomic_write(path, "wb") as f:
        f.write(data)
    os.chmod(path, mode)


def make_certs(directory: Path, robots: Sequence[str], hosts: Sequence[str] = ("localhost", "127.0.0.1"),
               days: int = 365) -> list[str]:
    """Write DIR/ca.pem and DIR/ca.key (the CA, P-256, `days` valid), and DIR/<name>/{ca.pem, cert.pem, key.pem}
    for `service` (its names: `hosts`, which clients dial), every robot and `viewer`; returns the identities.
    DIR must be new or empty (CERTS_DIR_NOT_EMPTY); keys are written 0600."""
    require("cryptography")
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    directory = Path(directory)
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        raise FieldlocError(Code.CERTS_DIR_NOT_EMPTY, f"{directory}: exists and is not an empty folder")
    now = datetime.datetime.now(datetime.timezone.utc)

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    def sign(subject: str, key, ca_key, issuer, extensions) -> x509.Certificate:
        builder = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
                   .issuer_name(issuer).public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=days)))
        for ext, critical in extensions:
            builder = builder.add_extension(ext, critical=critical)
        return builder.sign(ca_key, hashes.SHA256())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fieldloc development CA")])
    ca = sign("fieldloc development CA", ca_key, ca_key, ca_name,
              [(x509.BasicConstraints(ca=True, path_length=0), True),
               (x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                              key_encipherment=False, data_encipherment=False, key_agreement=False,
                              encipher_only=False, decipher_only=False), True)])
    ca_pem = ca.public_bytes(serialization.Encoding.PEM)
    _write(directory / "ca.pem", ca_pem, 0o644)
    _write(directory / "ca.key", pem_key(ca_key), 0o600)
    names = [SERVICE, *robots, VIEWER]
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        sans = [x509.DNSName(name)]
        for h in hosts if name == SERVICE else ():
            try:
                sans.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                sans.append(x509.DNSName(h))
        cert = sign(name, key, ca_key, ca_name,
                    [(x509.BasicConstraints(ca=False, path_length=None), True),
                     (x509.SubjectAlternativeName(sans), False),
                     (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                      False)])
        _write(directory / name / "ca.pem", ca_pem, 0o644)
        _write(directory / name / "cert.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(directory / name / "key.pem", pem_key(key), 0o600)
    return names
