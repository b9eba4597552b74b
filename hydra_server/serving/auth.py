"""Who may call: per-robot bearer tokens, TLS / mutual-TLS credentials, and the listen policy.

A server that drives robots must not take commands from whoever reaches its port. Each robot
has a bearer token (``--tokens FILE``), checked before any handler runs in constant time against
every known token, never logged; a request may act only for its own token's robot id; the gRPC
health service stays open for orchestrators' probes. A non-loopback listener needs TLS or tokens,
or an explicit ``--insecure``. The tokens file format and each rule: docs/serving.md §3.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import os
import re
import ssl
import stat
from dataclasses import dataclass
from pathlib import Path

import grpc

from hydra_client.auth import read_pem

from .pem import PemError, pem_blocks

__all__ = ["MIN_TOKEN_CHARS", "OPEN_METHOD_PREFIXES", "AuthError", "TokenAuthInterceptor", "TokenTable",
           "authenticated_robot", "check_listen_policy", "is_loopback", "load_tokens", "server_credentials"]

log = logging.getLogger(__name__)

MIN_TOKEN_CHARS = 16  # ~96 bits from token_urlsafe: guessing is hopeless, typing mistakes are caught
MAX_TOKENS_FILE_BYTES = 1 << 20  # a fleet's tokens fit in far less
# Reachable without a token: health probes come from the orchestrator, not a robot.
OPEN_METHOD_PREFIXES = ("/grpc.health.v1.Health/",)
_FIELDS = re.compile(r"[ \t]+")
_METADATA_KEY = "authorization"
_SCHEME = "bearer "


class AuthError(ValueError):
    """A tokens file or TLS file that cannot be used; the message says which and why."""


@dataclass(frozen=True)
class TokenTable:
    """Known tokens (bytes) and the robot id each belongs to."""

    entries: tuple[tuple[bytes, str], ...]

    def robot_for(self, token: bytes) -> str | None:
        """The robot id of ``token``, or None. Constant time in the token's content: every entry
        is compared, whatever matched."""
        found = None
        for known, robot in self.entries:
            if hmac.compare_digest(known, token):
                found = robot
        return found

    def __len__(self) -> int:
        return len(self.entries)

    def __repr__(self) -> str:  # never print the tokens themselves
        return f"TokenTable({len(self.entries)} robots)"


def load_tokens(path: str | os.PathLike[str]) -> TokenTable:
    """Read a tokens file (docs/serving.md §3); AuthError names the line of a bad entry (never its token)."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_TOKENS_FILE_BYTES:
            raise AuthError(f"tokens file {str(p)!r} is larger than {MAX_TOKENS_FILE_BYTES} bytes")
        text = p.read_bytes().decode("utf-8")  # no newline translation: \r is no line break of its own
        mode = p.stat().st_mode
    except OSError as e:
        raise AuthError(f"tokens file {str(p)!r}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise AuthError(f"tokens file {str(p)!r} is not UTF-8 text") from None
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("tokens file %s is readable by other users (mode %o): chmod 600 it", p, stat.S_IMODE(mode))
    entries: list[tuple[bytes, str]] = []
    robots: set[str] = set()
    tokens: set[bytes] = set()
    # Lines as an editor counts them (str.splitlines also splits at \v, \f, \x1c..., which would
    # make the line numbers in errors wrong); fields split at spaces and tabs only.
    for n, raw in enumerate(text.split("\n"), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = _FIELDS.split(line)
        where = f"tokens file {str(p)!r} line {n}"
        if len(parts) != 2:
            raise AuthError(f"{where}: expected 'ROBOT_ID TOKEN' (two fields), got {len(parts)} fields")
        robot, token = parts
        if len(robot) > 64:
            raise AuthError(f"{where}: robot id is longer than 64 characters")
        if not robot.isprintable():  # it goes into logs and metric labels
            raise AuthError(f"{where}: robot id must be printable (no control characters)")
        if len(token) < MIN_TOKEN_CHARS or not token.isascii() or not token.isprintable():
            raise AuthError(f"{where} (robot {robot!r}): token must be at least {MIN_TOKEN_CHARS} printable "
                            f"ASCII characters")
        tb = token.encode("ascii")
        if robot in robots:
            raise AuthError(f"{where}: robot id {robot!r} appears twice")
        if tb in tokens:
            raise AuthError(f"{where} (robot {robot!r}): token already given to another robot")
        robots.add(robot)
        tokens.add(tb)
        entries.append((tb, robot))
    if not entries:
        raise AuthError(f"tokens file {str(p)!r} has no 'ROBOT_ID TOKEN' lines")
    return TokenTable(tuple(entries))


def _bearer(metadata) -> bytes | None:
    for key, value in metadata or ():
        if key == _METADATA_KEY:
            text = value.decode("latin-1") if isinstance(value, bytes) else str(value)
            if text[:len(_SCHEME)].lower() == _SCHEME:
                return text[len(_SCHEME):].strip().encode("latin-1", "replace")
            return b""
    return None


def _robot_of(tokens: TokenTable, metadata) -> tuple[bytes | None, str | None]:
    """(the bearer token sent, or None; the robot it belongs to, or None)."""
    token = _bearer(metadata)
    return token, (tokens.robot_for(token) if token else None)


def authenticated_robot(tokens: TokenTable | None, context) -> str | None:
    """The robot id of the call's bearer token (None when tokens are off or it is unknown). The
    servicer re-reads it from the call's metadata: an aio interceptor cannot pass values on."""
    return None if tokens is None else _robot_of(tokens, context.invocation_metadata())[1]


def _deny(handler: grpc.RpcMethodHandler, code: grpc.StatusCode, message: str) -> grpc.RpcMethodHandler:
    """A handler of the same kind as ``handler`` that ends the call with ``code``."""

    async def unary(request, context):
        await context.abort(code, message)

    async def streaming(request_or_iterator, context):
        await context.abort(code, message)
        yield  # pragma: no cover -- makes this an async generator; abort raises first

    kw = {"request_deserializer": handler.request_deserializer, "response_serializer": handler.response_serializer}
    if handler.unary_unary:
        return grpc.unary_unary_rpc_method_handler(unary, **kw)
    if handler.unary_stream:
        return grpc.unary_stream_rpc_method_handler(streaming, **kw)
    if handler.stream_unary:
        return grpc.stream_unary_rpc_method_handler(unary, **kw)
    return grpc.stream_stream_rpc_method_handler(streaming, **kw)


class TokenAuthInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for a call without a known bearer token (health probes excepted).

    ``on_denied(method)`` is called for each refused call (metrics)."""

    def __init__(self, tokens: TokenTable, on_denied=None):
        self.tokens = tokens
        self.on_denied = on_denied

    async def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(OPEN_METHOD_PREFIXES):
            return await continuation(handler_call_details)
        token, robot = _robot_of(self.tokens, handler_call_details.invocation_metadata)
        if robot is None:
            handler = await continuation(handler_call_details)
            if handler is None:  # unknown method: let gRPC answer UNIMPLEMENTED
                return None
            why = "no bearer token" if token is None else "unknown bearer token"
            log.warning("refused %s: %s", method, why)
            if self.on_denied is not None:
                self.on_denied(method)
            return _deny(handler, grpc.StatusCode.UNAUTHENTICATED,
                         f"authorization: {why}; send metadata 'authorization: Bearer TOKEN' "
                         f"with a token this server knows")
        return await continuation(handler_call_details)


def _read(path: str | os.PathLike[str], what: str) -> bytes:
    try:
        return read_pem(path, what)
    except ValueError as e:
        raise AuthError(str(e)) from None


_CERTIFICATE_LABELS = ("CERTIFICATE", "X509 CERTIFICATE", "TRUSTED CERTIFICATE")


def _blocks(data: bytes, path, what: str, wanted) -> list[tuple[str, bytes]]:
    """The PEM blocks of ``data`` whose label ``wanted`` accepts; AuthError naming ``what``, the
    file and the line when it is not well formed or holds none."""
    try:
        blocks = [(label, der) for label, der in pem_blocks(data) if wanted(label)]
    except PemError as e:
        raise AuthError(f"{what} {str(path)!r} {e}") from None
    if not blocks:
        raise AuthError(f"{what} {str(path)!r}: no PEM block of the kind expected in it")
    return blocks


def _certificates(data: bytes, path, what: str) -> None:
    """AuthError naming ``what`` unless ``data`` holds PEM certificates, each of them whole and
    parsed by OpenSSL."""
    blocks = _blocks(data, path, what, lambda label: label in _CERTIFICATE_LABELS)
    for i, (label, der) in enumerate(blocks, start=1):
        if label == "TRUSTED CERTIFICATE":  # OpenSSL's own variant (a certificate and more): left to it
            continue
        try:
            ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_verify_locations(cadata=der)
        except (ssl.SSLError, ValueError) as e:
            raise AuthError(f"{what} {str(path)!r}: certificate {i} of {len(blocks)} is damaged "
                            f"({_reason(e)})") from None


def _reason(e: Exception) -> str:
    """OpenSSL's reason, without the ``(_ssl.c:NNNN)`` of where CPython saw it."""
    return re.sub(r"\s*\(_ssl\.c:\d+\)", "", str(e)) or type(e).__name__


def _check_pair(cert, key) -> None:
    """AuthError naming --tls-key unless ``key`` is an unencrypted private key for ``cert``'s
    certificate. Checked here, at start: gRPC finds out only when it binds, and says less."""
    def encrypted():  # OpenSSL would otherwise prompt on the terminal
        raise AuthError(f"--tls-key {str(key)!r}: the key is encrypted; gRPC needs an unencrypted key "
                        f"(readable by this user only)")

    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(cert, key, password=encrypted)
    except ssl.SSLError as e:
        if e.reason == "KEY_VALUES_MISMATCH":
            raise AuthError(f"--tls-key {str(key)!r} does not match --tls-cert {str(cert)!r} (the private key of "
                            f"another certificate)") from None
        raise AuthError(f"--tls-key {str(key)!r}: OpenSSL cannot load it as the private key of --tls-cert "
                        f"{str(cert)!r} ({_reason(e)})") from None
    except OSError as e:  # the file went away between the two reads
        raise AuthError(f"--tls-key {str(key)!r}: {e.strerror or e}") from None


def server_credentials(cert: str | os.PathLike[str], key: str | os.PathLike[str],
                       client_ca: str | os.PathLike[str] | None = None) -> grpc.ServerCredentials:
    """TLS credentials from PEM files; with ``client_ca``, mutual TLS: a client must present a
    certificate signed by that CA or the handshake fails. Each file is parsed here and the key
    checked against the certificate, so a bad one is an AuthError naming its flag."""
    chain, private = _read(cert, "--tls-cert"), _read(key, "--tls-key")
    ca = _read(client_ca, "--tls-client-ca") if client_ca is not None else None
    _certificates(chain, cert, "--tls-cert")
    _blocks(private, key, "--tls-key", lambda label: label.endswith("PRIVATE KEY"))
    _check_pair(cert, key)
    if ca is not None:
        _certificates(ca, client_ca, "--tls-client-ca")
    return grpc.ssl_server_credentials([(private, chain)], root_certificates=ca, require_client_auth=ca is not None)


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1); a wildcard is not loopback."""
    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def check_listen_policy(host: str, *, tls: bool, tokens: bool, insecure: bool) -> None:
    """Refuse (AuthError, saying why) to serve a non-loopback address with neither TLS nor
    tokens unless ``insecure``; warn when tokens would travel in clear text."""
    if is_loopback(host):
        return
    if not (tls or tokens or insecure):
        raise AuthError(f"refusing to listen on {host!r} without TLS or tokens: any host that can reach it "
                        f"could drive the robots. Give --tls-cert/--tls-key (and --tls-client-ca for mutual "
                        f"TLS) and/or --tokens FILE, or --insecure on a network you trust")
    if insecure and not (tls or tokens):
        log.warning("--insecure: serving %s with no TLS and no tokens; anyone on the network can call it", host)
    elif tokens and not tls:
        log.warning("tokens without TLS on %s: bearer tokens cross the network in clear text", host)
