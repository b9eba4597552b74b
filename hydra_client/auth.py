"""Client-side credentials: TLS / mutual-TLS channel credentials and the per-robot bearer token.

    creds = tls_credentials("ca.pem")                                  # TLS
    creds = tls_credentials("ca.pem", cert="robot.pem", key="robot.key")  # mutual TLS
    client = HydraClient("gpu-box:50051", credentials=creds, token=open("token").read().strip())

The token goes out as ``authorization: Bearer TOKEN`` metadata on every call, Drive streams and
their reconnects included. It is never logged or shown in a repr.
"""
from __future__ import annotations

import collections

import grpc

__all__ = ["MAX_PEM_BYTES", "BearerTokenInterceptor", "read_pem", "tls_credentials"]

MAX_PEM_BYTES = 4 << 20  # a certificate chain is a few kB, a system's whole CA bundle under 1 MB


def read_pem(path, what: str) -> bytes:
    """A PEM file's bytes; ValueError naming ``what`` when unreadable, too large or not PEM."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_PEM_BYTES + 1)  # at most that, whatever the path is (/dev/zero)
    except OSError as e:
        raise ValueError(f"{what}: cannot read {str(path)!r}: {e.strerror or e}") from None
    if len(data) > MAX_PEM_BYTES:
        raise ValueError(f"{what} {str(path)!r} is larger than {MAX_PEM_BYTES} bytes: expected a PEM file")
    if b"-----BEGIN" not in data:
        raise ValueError(f"{what}: {str(path)!r} is not a PEM file")
    return data


def tls_credentials(root_ca=None, cert=None, key=None) -> grpc.ChannelCredentials:
    """``grpc.ChannelCredentials`` from PEM files: ``root_ca`` verifies the server (None = the
    system's roots); ``cert`` + ``key`` are this robot's certificate for mutual TLS."""
    if (cert is None) != (key is None):
        raise ValueError("cert and key: give both (mutual TLS) or neither")
    return grpc.ssl_channel_credentials(
        root_certificates=read_pem(root_ca, "root_ca") if root_ca is not None else None,
        private_key=read_pem(key, "key") if key is not None else None,
        certificate_chain=read_pem(cert, "cert") if cert is not None else None)


class _Details(collections.namedtuple("_Details", ("method", "timeout", "metadata", "credentials",
                                                    "wait_for_ready", "compression")),
               grpc.ClientCallDetails):
    pass


class BearerTokenInterceptor(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                             grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds ``authorization: Bearer TOKEN`` to every call's metadata."""

    def __init__(self, token: str):
        token = str(token).strip()
        if not token or not token.isascii() or not token.isprintable() or " " in token:
            raise ValueError("token: expected printable ASCII without spaces (the token from the server's "
                             "tokens file)")
        self._header = ("authorization", f"Bearer {token}")

    def __repr__(self) -> str:
        return "BearerTokenInterceptor(<token hidden>)"

    def _details(self, d) -> _Details:
        md = [(k, v) for k, v in (d.metadata or ()) if k != "authorization"]
        md.append(self._header)
        return _Details(d.method, d.timeout, md, d.credentials, getattr(d, "wait_for_ready", None),
                        getattr(d, "compression", None))

    def intercept_unary_unary(self, continuation, client_call_details, request):
        return continuation(self._details(client_call_details), request)

    def intercept_unary_stream(self, continuation, client_call_details, request):
        return continuation(self._details(client_call_details), request)

    def intercept_stream_unary(self, continuation, client_call_details, request_iterator):
        return continuation(self._details(client_call_details), request_iterator)

    def intercept_stream_stream(self, continuation, client_call_details, request_iterator):
        return continuation(self._details(client_call_details), request_iterator)


def with_token(channel: grpc.Channel, token: str | None) -> grpc.Channel:
    """``channel`` with the bearer-token interceptor (unchanged when ``token`` is None)."""
    return channel if token is None else grpc.intercept_channel(channel, BearerTokenInterceptor(token))
