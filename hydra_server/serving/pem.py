"""PEM files read as strictly as gRPC's TLS library reads them (RFC 7468 with its common
leniencies): lines end at ``\\n`` (trailing spaces, tabs and ``\\r`` ignored), a block runs from a
``-----BEGIN LABEL-----`` line to the matching ``-----END LABEL-----`` line, its body is base64
(header lines such as ``Proc-Type:`` and blank lines aside), and the DER it decodes to is whole
ASN.1 elements, nothing cut or left over. Text outside blocks is allowed.

OpenSSL, which checks the files at start (:mod:`.auth`), skips what it cannot read; reading the
blocks here first is what lets a damaged file be named, with its line, before gRPC refuses it at
bind time with no reason.
"""

from __future__ import annotations

import base64
import binascii
import re

__all__ = ["PemError", "pem_blocks"]

_BEGIN = re.compile(rb"-----BEGIN ([A-Z0-9 ]{1,64})-----")
_END = re.compile(rb"-----END ([A-Z0-9 ]{1,64})-----")
_BASE64 = re.compile(rb"[A-Za-z0-9+/]*={0,2}")
_HEADER = re.compile(rb"[A-Za-z][A-Za-z0-9-]*:.*")


class PemError(ValueError):
    """A PEM file that is not well formed; the message names the line."""


def _der_elements(der: bytes) -> int:
    """How many whole ASN.1 elements ``der`` is; PemError when one is cut short."""
    at, count = 0, 0
    while at < len(der):
        if at + 2 > len(der):
            raise PemError("its DER ends inside an element header")
        first = der[at + 1]
        if first < 0x80:
            size, header = first, 2
        else:
            n = first & 0x7F
            if not 1 <= n <= 4 or at + 2 + n > len(der):
                raise PemError("its DER has a length field it cannot hold")
            size, header = int.from_bytes(der[at + 2:at + 2 + n], "big"), 2 + n
        if at + header + size > len(der):
            raise PemError(f"its DER is cut short ({len(der) - at - header} of {size} bytes)")
        at += header + size
        count += 1
    return count


def pem_blocks(data: bytes) -> list[tuple[str, bytes]]:
    """The (label, DER) of each block of ``data``, in order; PemError naming the line of the
    first problem. A CERTIFICATE block holds exactly one element, other blocks at least one."""
    blocks: list[tuple[str, bytes]] = []
    label, body, began = None, [], 0
    for n, raw in enumerate(data.split(b"\n"), start=1):
        line = raw.rstrip(b" \t\r")
        if label is None:
            m = _BEGIN.fullmatch(line)
            if m:
                label, body, began = m.group(1), [], n
            continue
        m = _END.fullmatch(line)
        if m:
            if m.group(1) != label:
                raise PemError(f"line {n}: END {m.group(1).decode()} closes BEGIN {label.decode()} of line {began}")
            try:
                der = base64.b64decode(b"".join(body), validate=True)
            except binascii.Error as e:
                raise PemError(f"line {began}: the {label.decode()} block is not whole base64 ({e})") from None
            try:
                count = _der_elements(der)
            except PemError as e:
                raise PemError(f"line {began}: the {label.decode()} block is damaged: {e}") from None
            if count == 0 or (label == b"CERTIFICATE" and count != 1):
                raise PemError(f"line {began}: the {label.decode()} block holds {count} DER elements, expected "
                               f"{'one' if label == b'CERTIFICATE' else 'at least one'}")
            blocks.append((label.decode(), der))
            label = None
        elif _BASE64.fullmatch(line):
            if line:
                body.append(line)
        elif not body and _HEADER.fullmatch(line):
            continue  # RFC 1421 headers before the base64: an encrypted key's Proc-Type, DEK-Info
        else:
            raise PemError(f"line {n}: not base64, inside the {label.decode()} block of line {began}")
    if label is not None:
        raise PemError(f"line {began}: the {label.decode()} block has no END line (is the file cut short?)")
    return blocks
