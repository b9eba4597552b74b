"""A throwaway PKI for the TLS tests: a CA, certificates it signs, their keys, as PEM files.
Shared by the TLS tests (test_security, test_auth_fuzz)."""

import datetime
import ipaddress

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

__all__ = ["make_pki", "new_cert", "new_key", "write_pem"]


def new_key():
    return ec.generate_private_key(ec.SECP256R1())


def new_cert(subject, key, issuer, issuer_key, *, ca=False, san=None):
    now = datetime.datetime.now(datetime.timezone.utc)
    b = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
         .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer)]))
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if san:
        b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
    return b.sign(issuer_key, hashes.SHA256())


def write_pem(path, cert=None, key=None):
    """``cert`` (or, without one, ``key``, unencrypted PKCS#8) as PEM at ``path``; returns it."""
    if cert is not None:
        path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    else:
        path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return path


def make_pki(d):
    """In folder ``d``: a test CA, a server certificate for localhost signed by it, a robot's, and a
    rogue CA with a certificate of its own; name -> path."""
    ca_key = new_key()
    ca = new_cert("hydra-test-ca", ca_key, "hydra-test-ca", ca_key, ca=True)
    srv_key, robot_key, rogue_key = new_key(), new_key(), new_key()
    san = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    rogue_ca = new_cert("rogue-ca", rogue_key, "rogue-ca", rogue_key, ca=True)
    return {
        "ca": write_pem(d / "ca.pem", ca),
        "server_cert": write_pem(d / "server.pem", new_cert("localhost", srv_key, "hydra-test-ca", ca_key, san=san)),
        "server_key": write_pem(d / "server.key", key=srv_key),
        "robot_cert": write_pem(d / "robot.pem", new_cert("robot-1", robot_key, "hydra-test-ca", ca_key)),
        "robot_key": write_pem(d / "robot.key", key=robot_key),
        "rogue_cert": write_pem(d / "rogue.pem", new_cert("rogue", rogue_key, "rogue-ca", rogue_key)),
        "rogue_key": write_pem(d / "rogue.key", key=rogue_key),
        "rogue_ca": write_pem(d / "rogue_ca.pem", rogue_ca),
    }
