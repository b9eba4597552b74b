"""Which servers a :class:`~hydra_client.HydraClient` talks to: a gRPC name-resolver target,
checked before gRPC sees it.

gRPC takes any string and fails only the calls, later, with UNAVAILABLE; a mistyped target is
cheaper to catch when the client is built. The forms and what each resolves to: docs/client.md §6.
"""
from __future__ import annotations

import ipaddress
import re
from collections.abc import Sequence
from typing import Any

__all__ = ["EXPECTED", "grpc_target"]

EXPECTED = ("'host:port', 'dns:///name:port', 'ipv4:a.b.c.d:port[,...]', 'ipv6:[addr]:port[,...]', "
            "'unix:/path', 'unix-abstract:name', or a list of 'ip:port' addresses")

# RFC 1123 labels (underscores too: some internal names carry them); a trailing dot = fully qualified.
_LABEL = r"[A-Za-z0-9_](?:[A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?"
_HOSTNAME = re.compile(rf"^(?=.{{1,253}}$){_LABEL}(?:\.{_LABEL})*\.?$")
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def _bad(target: Any, why: str) -> ValueError:
    return ValueError(f"target: {why}; expected {EXPECTED}, got {target!r}")


def _port(text: str, target: Any) -> int:
    # gRPC's dns resolver would quietly use 443 without one; no hydra-server listens there.
    if not text:
        raise _bad(target, "no port")
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise _bad(target, f"port {text!r} is not in 1..65535")
    return int(text)


def _ip(text: str, version: int):
    try:
        addr = ipaddress.ip_address(text.replace("%25", "%"))  # a URI escapes an IPv6 zone's '%'
    except ValueError:
        return None
    return addr if addr.version == version else None


def _split_host_port(hostport: str, target: Any) -> tuple[str, int, bool]:
    """(host, port, bracketed) of 'host:port' or '[v6]:port'."""
    if hostport.startswith("["):
        host, sep, rest = hostport[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise _bad(target, "an IPv6 address takes the form '[addr]:port'")
        return host, _port(rest[1:], target), True
    host, sep, port = hostport.rpartition(":")
    if not sep:
        raise _bad(target, "no port")
    if ":" in host:
        raise _bad(target, "an IPv6 address needs brackets: '[addr]:port'")
    return host, _port(port, target), False


def _check_host_port(hostport: str, target: Any) -> None:
    host, _, bracketed = _split_host_port(hostport, target)
    if bracketed:
        if _ip(host, 6) is None:
            raise _bad(target, f"{host!r} is not an IPv6 address")
    elif not _HOSTNAME.match(host):
        raise _bad(target, f"{host!r} is not a host name or IPv4 address")


def _check_ip_list(addresses: str, version: int, target: Any) -> None:
    if not addresses:
        raise _bad(target, f"ipv{version}: lists no address")
    for hostport in addresses.split(","):
        host, _, bracketed = _split_host_port(hostport, target)
        if _ip(host, version) is None or bracketed != (version == 6):
            form = "'[addr]:port'" if version == 6 else "'a.b.c.d:port'"
            raise _bad(target, f"ipv{version}: takes IPv{version} addresses as {form} (names are not "
                               f"resolved there), not {hostport!r}")


def _check_string(target: str) -> str:
    scheme, sep, rest = target.partition(":")
    if not sep:
        raise _bad(target, "no port")
    if scheme == "dns":
        if rest.startswith("//"):  # dns://[dns-server]/name:port
            _server, slash, rest = rest[2:].partition("/")
            if not slash:
                raise _bad(target, "dns://SERVER/ must end with '/' before the name ('dns:///name:port')")
        _check_host_port(rest, target)
    elif scheme in ("ipv4", "ipv6"):
        _check_ip_list(rest, int(scheme[-1]), target)
    elif scheme in ("unix", "unix-abstract"):
        path = rest[2:] if scheme == "unix" and rest.startswith("//") else rest
        if not path or (rest.startswith("//") and not path.startswith("/")):
            raise _bad(target, f"{scheme}: needs a socket path ('unix:/run/hydra.sock', 'unix:///run/hydra.sock')")
    elif _SCHEME.match(target) and (":" in rest or "/" in rest):
        raise _bad(target, f"unknown scheme {scheme!r}")
    else:  # no scheme: gRPC reads it as dns:///host:port
        _check_host_port(target, target)
    return target


def _address_list(addresses: Sequence[Any]) -> str:
    """'ipv4:a:p,b:p' or 'ipv6:[a]:p,[b]:p' from IP 'host:port' strings of one family."""
    if not addresses:
        raise ValueError(f"target: an address list needs at least one 'ip:port', got {addresses!r}")
    versions = []
    for i, item in enumerate(addresses):
        if not isinstance(item, str):
            raise ValueError(f"target[{i}]: expected an 'ip:port' string, got {item!r}")  # noqa: TRY004
        host, _, _ = _split_host_port(item, item)
        ip = _ip(host, 4) or _ip(host, 6)
        if ip is None:
            # ipv4:/ipv6: targets are not resolved, and gRPC has no target that resolves several
            # names: one DNS name with a record per server does that (dns:///name:port).
            raise ValueError(f"target[{i}]: {item!r} is not an IP address; a list takes 'a.b.c.d:port' or "
                             "'[v6]:port' only, for names give one 'dns:///name:port' whose name resolves to "
                             "every server")
        versions.append(ip.version)
    if len(set(versions)) > 1:
        raise ValueError(f"target: {list(addresses)!r} mixes IPv4 and IPv6; one gRPC target holds one family "
                         "(ipv4: or ipv6:)")
    return f"ipv{versions[0]}:" + ",".join(addresses)


def grpc_target(target: Any) -> str:
    """The gRPC target string for ``target``: a target string (returned unchanged once checked)
    or a list of 'ip:port' addresses (joined into one 'ipv4:' or 'ipv6:' target). ValueError
    naming ``target`` and the accepted forms otherwise."""
    if isinstance(target, str):
        if not target or target != target.strip():
            raise _bad(target, "empty or padded with spaces")
        return _check_string(target)
    if isinstance(target, (list, tuple)):
        return _check_string(_address_list(target))
    raise _bad(target, f"not a string or list but {type(target).__name__}")
