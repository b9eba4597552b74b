"""Fuzzing the server's security files: the tokens file (``load_tokens``) and the TLS PEM files
(``server_credentials``). Real files are mutated (truncations, bit flips, inserted and deleted
bytes, huge lines, binary and nested junk, line separators, wrong types: a directory, an empty
file); each must load or raise an AuthError naming the file, and for a bad entry its line,
never another exception and never a token. The default run is a short deterministic corpus; the
slow-marked run goes through 1000 files per reader (``-m slow``)."""

import random
import re

import pytest

pytest.importorskip("grpc")
pytest.importorskip("cryptography.x509")

from hydra_server.serving.auth import MAX_TOKENS_FILE_BYTES, AuthError, load_tokens, server_credentials
from pki import make_pki

TOKENS = ["tok-alpha-0123456789abcdef", "tok-bravo-fedcba9876543210", "tok-charlie-00112233445566"]
TOKENS_TEXT = (f"# fleet of three\nalpha {TOKENS[0]}\n\n  bravo\t{TOKENS[1]}  \n# spare\r\n"
               f"charlie {TOKENS[2]}\n").encode()
SHORT, LONG = 150, 1000  # files per reader: the default run, the slow one
_JUNK = [b"\x00", b"\xff\xfe", b"\r", b"\x0b", b"\x0c", b"\x1c", b"\x85", "\u2028".encode(), b"\xef\xbb\xbf",
         b"[" * 200, b"{\"x\":" * 50, b"-----BEGIN CERTIFICATE-----", b"-----END PRIVATE KEY-----", b"#", b" ", b"\t"]


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One to three random edits of ``data``."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        kind = rng.randrange(8)
        at = rng.randrange(len(out) + 1)
        if kind == 0:  # truncated
            del out[at:]
        elif kind == 1 and out:  # bit flips
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(out))
                out[i] ^= 1 << rng.randrange(8)
        elif kind == 2:  # junk inserted
            out[at:at] = rng.choice(_JUNK) * rng.randint(1, 3)
        elif kind == 3:  # bytes deleted
            del out[at:at + rng.randint(1, 40)]
        elif kind == 4:  # a huge line
            out[at:at] = bytes([rng.choice(b"aZ09-_ \t")]) * rng.choice([100, 10_000, 300_000])
        elif kind == 5:  # random bytes
            out[at:at] = rng.randbytes(rng.randint(1, 64))
        elif kind == 6:  # a line repeated
            lines = bytes(out).split(b"\n")
            i = rng.randrange(len(lines))
            lines.insert(i, lines[i])
            out = bytearray(b"\n".join(lines))
        else:  # a line dropped
            lines = bytes(out).split(b"\n")
            del lines[rng.randrange(len(lines))]
            out = bytearray(b"\n".join(lines))
    return bytes(out)


def _fixed_cases(data: bytes) -> list[bytes]:
    """The cases every run has: empty, cut at the ends, binary, oversized."""
    return [b"", data[:1], data[:len(data) // 2], data[:-1], b"\x00" * 64, bytes(range(256)),
            data + b"x" * (MAX_TOKENS_FILE_BYTES + 1), data.replace(b"\n", b"\r"), data.replace(b"\n", b"\x0b")]


def corpus(data: bytes, n: int, seed: int) -> list[bytes]:
    rng = random.Random(seed)
    fixed = _fixed_cases(data)
    return fixed + [mutate(data, rng) for _ in range(n - len(fixed))]


def check_tokens_file(path, data: bytes) -> str:
    """``load_tokens(path)`` loads or fails as it should; returns "ok" or the error."""
    try:
        table = load_tokens(path)
    except AuthError as e:
        message = str(e)
        assert repr(str(path)) in message, message
        assert not any(t in message for t in TOKENS), message
        m = re.search(r"\bline (\d+)\b", message)
        if m:  # the line named is one an editor shows, and holds an entry
            lines = data.decode("utf-8").split("\n")
            n = int(m.group(1))
            assert 1 <= n <= len(lines), (message, n, len(lines))
            entry = lines[n - 1].strip()
            assert entry and not entry.startswith("#"), (message, lines[n - 1])
        return message
    assert len(table) >= 1 and all(r.isprintable() and len(r) <= 64 for _, r in table.entries)
    return "ok"


def _run_tokens(tmp_path, n, seed):
    p = tmp_path / "tokens.txt"
    p.touch(mode=0o600)  # not the "readable by other users" warning, every time
    outcomes = []
    for data in corpus(TOKENS_TEXT, n, seed):
        p.write_bytes(data)
        outcomes.append(check_tokens_file(p, data))
    assert "ok" in outcomes and len(set(outcomes)) > 5  # the corpus reaches several of the checks
    return outcomes


def test_tokens_file_fuzz_short(tmp_path):
    _run_tokens(tmp_path, SHORT, seed=0)


@pytest.mark.slow
def test_tokens_file_fuzz_long(tmp_path):
    _run_tokens(tmp_path, LONG, seed=1)


def test_tokens_file_wrong_types(tmp_path):
    for path in (tmp_path, tmp_path / "missing.txt"):
        with pytest.raises(AuthError, match=re.escape(repr(str(path)))):
            load_tokens(path)


@pytest.mark.parametrize("text, needle", [
    ("alpha\x1btok-alpha-0123456789abcdef\n", "expected 'ROBOT_ID TOKEN'"),  # no separator: one field
    ("al\x1bpha tok-alpha-0123456789abcdef\n", "robot id must be printable"),
    ("\x0balpha tok-alpha-0123456789abcdef\nbravo\n", "line 2:"),
    ("alpha tok-alpha-0123456789abcdef\x1cbravo\n", "line 1 (robot 'alpha'): token must be"),
])
def test_tokens_file_lines_are_what_an_editor_shows(tmp_path, text, needle):
    p = tmp_path / "t.txt"
    p.write_text(text)
    with pytest.raises(AuthError, match=re.escape(needle)):
        load_tokens(p)


# --- TLS files -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


_ROLES = {"--tls-cert": "server_cert", "--tls-key": "server_key", "--tls-client-ca": "ca"}


def _run_tls(pki, tmp_path, n, seed, bind=False):
    outcomes = []
    for i, (flag, role) in enumerate(_ROLES.items()):
        bad = tmp_path / f"mutated-{role}.pem"
        for data in corpus(pki[role].read_bytes(), n // len(_ROLES), seed + i):
            bad.write_bytes(data)
            files = {f: (bad if f == flag else pki[r]) for f, r in _ROLES.items()}
            try:
                creds = server_credentials(files["--tls-cert"], files["--tls-key"], files["--tls-client-ca"])
            except AuthError as e:
                assert flag in str(e) and repr(str(bad)) in str(e), (flag, str(e))
                outcomes.append(str(e).split(":")[0])
                continue
            outcomes.append("ok")
            if bind:  # what OpenSSL accepted, gRPC serves with
                _bind(creds)
    assert "ok" in outcomes and len(set(outcomes)) > 3
    return outcomes


def _bind(creds):
    from concurrent import futures

    import grpc

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    try:
        assert server.add_secure_port("127.0.0.1:0", creds) != 0
        server.start()
    finally:
        server.stop(0)


def test_tls_files_fuzz_short(pki, tmp_path):
    _run_tls(pki, tmp_path, SHORT, seed=0, bind=True)


@pytest.mark.slow
def test_tls_files_fuzz_long(pki, tmp_path):
    _run_tls(pki, tmp_path, 3 * LONG, seed=10, bind=True)


def test_pem_files_are_bounded(tmp_path, pki):
    from hydra_client.auth import MAX_PEM_BYTES

    big = tmp_path / "big.pem"
    big.write_bytes(pki["server_cert"].read_bytes() + b"x" * MAX_PEM_BYTES)
    with pytest.raises(AuthError, match="--tls-cert .*larger than"):
        server_credentials(big, pki["server_key"])
