#!/usr/bin/env python3
"""Independent check of the link's golden datagrams (docs/wire-protocol.md).

Reads the GOLDEN table from services/src/link/wire.rs, opens each datagram with the Python
`cryptography` package's RFC 8439 ChaCha20-Poly1305 under an HChaCha20 subkey (which is what
XChaCha20-Poly1305 is), checks the header, and prints every body field. A second
implementation agreeing with the Rust one is what makes the golden bytes a specification.

    python3 docs/wire-protocol-check.py
"""
import pathlib
import re
import struct
import sys

from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

ROOT = pathlib.Path(__file__).resolve().parent.parent
KEY = bytes(range(32))  # the golden key of the Rust tests
LAYOUTS = {  # type code: (name, struct format of the body)
    1: ("Command", "<IIddq"),
    2: ("Stop", "<I"),
    3: ("Feedback", "<IIddd5dqI"),
    4: ("Ping", "<q"),
    5: ("Pong", "<qqq"),
    6: ("Health", "<" + "IIII" * 6 + "IIIIIIIq"),
    7: ("Notice", "<IIIq"),
}


def rotl(v, c):
    return ((v << c) & 0xFFFFFFFF) | (v >> (32 - c))


def quarter(s, a, b, c, d):
    s[a] = (s[a] + s[b]) & 0xFFFFFFFF; s[d] = rotl(s[d] ^ s[a], 16)
    s[c] = (s[c] + s[d]) & 0xFFFFFFFF; s[b] = rotl(s[b] ^ s[c], 12)
    s[a] = (s[a] + s[b]) & 0xFFFFFFFF; s[d] = rotl(s[d] ^ s[a], 8)
    s[c] = (s[c] + s[d]) & 0xFFFFFFFF; s[b] = rotl(s[b] ^ s[c], 7)


def hchacha20(key, nonce16):
    s = [0x61707865, 0x3320646E, 0x79622D32, 0x6B206574]
    s += list(struct.unpack("<8I", key)) + list(struct.unpack("<4I", nonce16))
    for _ in range(10):
        quarter(s, 0, 4, 8, 12); quarter(s, 1, 5, 9, 13)
        quarter(s, 2, 6, 10, 14); quarter(s, 3, 7, 11, 15)
        quarter(s, 0, 5, 10, 15); quarter(s, 1, 6, 11, 12)
        quarter(s, 2, 7, 8, 13); quarter(s, 3, 4, 9, 14)
    return struct.pack("<8I", *(s[0:4] + s[12:16]))


def golden():
    src = (ROOT / "services/src/link/wire.rs").read_text()
    table = src[src.index("const GOLDEN: ["):]
    table = table[: table.index("    ];")]
    for m in re.finditer(r"MessageType::(\w+),\s*concat!\((.*?)\)", table, re.S):
        yield m.group(1), bytes.fromhex("".join(re.findall(r'"([0-9a-f]*)"', m.group(2))))


def main():
    # draft-irtf-cfrg-xchacha-03 §2.2.1 test vector for HChaCha20.
    n = bytes.fromhex("000000090000004a0000000031415927")
    assert hchacha20(bytes(range(32)), n).hex() == (
        "82413b4227b27bfed30e42508a877d73a0f9e4d58a74a853c12ec41326d3ecdc")
    count = 0
    for name, d in golden():
        header, body, tag = d[:32], d[32:-16], d[-16:]
        magic, ver, typ, direction, r0, r1, r2, session, seq, stamp = struct.unpack(
            "<2sBBBBBBQQq", header)
        assert (magic, ver, (r0, r1, r2)) == (b"YL", 1, (0, 0, 0)), name
        assert LAYOUTS[typ][0] == name, (typ, name)
        nonce = bytes([direction]) + bytes(7) + struct.pack("<QQ", session, seq)
        subkey = hchacha20(KEY, nonce[:16])
        plain = ChaCha20Poly1305(subkey).decrypt(bytes(4) + nonce[16:], body + tag, header)
        fields = struct.unpack(LAYOUTS[typ][1], plain)
        print(f"{name:8} type {typ} dir {direction} session {session:#x} seq {seq} "
              f"stamp {stamp} len {len(d)}: {fields}")
        count += 1
    assert count == 7, count
    print("all 7 golden datagrams verify")


if __name__ == "__main__":
    sys.exit(main())
