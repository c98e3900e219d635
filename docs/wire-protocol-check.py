#!/usr/bin/env python3
"""Independent check of the link's golden vectors, version 2 (docs/wire-protocol.md).

A second implementation agreeing with the Rust one is what makes the golden bytes a
specification. This one is written from the Noise Protocol Framework specification (revision
34: HandshakeState, SymmetricState, HKDF with HMAC-BLAKE2s) and WireGuard's mac1, with
Python's hashlib (BLAKE2s) and hmac, and the `cryptography` package's X25519 and RFC 8439
ChaCha20-Poly1305. It shares no code with the Rust crates.

1. The golden handshake (link/testdata/golden-init.hex, golden-response.hex,
   golden-keys.hex): the same static, ephemeral and pre-shared keys give exactly the same
   initiation and response bytes and the same two transport keys.
2. The golden transport datagrams (link/testdata/golden-transport.txt): each opens under the
   golden transport keys, with the header as associated data and the counter as nonce, and its
   header and body fields are printed.

    python3 docs/wire-protocol-check.py        # exit 0: everything agrees
"""
import hashlib
import hmac
import pathlib
import struct
import sys

from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives import serialization

ROOT = pathlib.Path(__file__).resolve().parent.parent
DATA = ROOT / "link/testdata"

PROTOCOL = b"Noise_IKpsk2_25519_ChaChaPoly_BLAKE2s"
PROLOGUE = b"yonder-link v2"
HASHLEN = 32


def key(b):
    """The golden keys of the Rust tests: bytes b, b+1, ..., b+31 (mod 256)."""
    return bytes((b + i) % 256 for i in range(32))


def blake2s(*parts):
    h = hashlib.blake2s()
    for p in parts:
        h.update(p)
    return h.digest()


def hmac_blake2s(k, data):
    return hmac.new(k, data, hashlib.blake2s).digest()


def hkdf(ck, ikm, n):
    temp = hmac_blake2s(ck, ikm)
    out, prev = [], b""
    for i in range(1, n + 1):
        prev = hmac_blake2s(temp, prev + bytes([i]))
        out.append(prev)
    return out


def public(sk):
    raw = X25519PrivateKey.from_private_bytes(sk).public_key()
    return raw.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def dh(sk, pk):
    return X25519PrivateKey.from_private_bytes(sk).exchange(X25519PublicKey.from_public_bytes(pk))


def nonce(n):
    return b"\x00" * 4 + struct.pack("<Q", n)


class Symmetric:
    """Noise SymmetricState with CipherState, ChaChaPoly and BLAKE2s."""

    def __init__(self):
        self.h = PROTOCOL.ljust(HASHLEN, b"\x00") if len(PROTOCOL) <= HASHLEN else blake2s(PROTOCOL)
        self.ck = self.h
        self.k = None
        self.n = 0

    def mix_hash(self, data):
        self.h = blake2s(self.h, data)

    def mix_key(self, ikm):
        self.ck, k = hkdf(self.ck, ikm, 2)
        self.k, self.n = k, 0

    def mix_key_and_hash(self, ikm):
        self.ck, temp_h, k = hkdf(self.ck, ikm, 3)
        self.mix_hash(temp_h)
        self.k, self.n = k, 0

    def encrypt_and_hash(self, plain):
        c = ChaCha20Poly1305(self.k).encrypt(nonce(self.n), plain, self.h)
        self.n += 1
        self.mix_hash(c)
        return c

    def decrypt_and_hash(self, c):
        p = ChaCha20Poly1305(self.k).decrypt(nonce(self.n), c, self.h)
        self.n += 1
        self.mix_hash(c)
        return p

    def split(self):
        return hkdf(self.ck, b"", 2)


def initiation(s_i, e_i, rs, psk, payload, sender_index):
    """Message 1 of IKpsk2 (-> e, es, s, ss) framed as the link frames it."""
    st = Symmetric()
    st.mix_hash(PROLOGUE)
    st.mix_hash(rs)                       # pre-message: <- s
    ei_pub = public(e_i)
    st.mix_hash(ei_pub)                   # e
    st.mix_key(ei_pub)                    # psk handshakes mix e into the key too
    st.mix_key(dh(e_i, rs))               # es
    enc_s = st.encrypt_and_hash(public(s_i))   # s
    st.mix_key(dh(s_i, rs))               # ss
    enc_p = st.encrypt_and_hash(payload)
    head = b"YL" + bytes([2, 1]) + struct.pack("<I", sender_index)
    body = head + ei_pub + enc_s + enc_p
    mac1 = hashlib.blake2s(body, digest_size=16, key=blake2s(b"mac1----", rs)).digest()
    return st, body + mac1 + b"\x00" * 16


def response(st, e_i, s_i, e_r, psk, payload, sender_index, receiver_index, initiator_pub):
    """Message 2 (<- e, ee, se, psk) written by the responder from the state after message 1
    (the same transcript on both sides until here)."""
    er_pub = public(e_r)
    st.mix_hash(er_pub)                   # e
    st.mix_key(er_pub)
    st.mix_key(dh(e_r, public(e_i)))      # ee
    st.mix_key(dh(e_r, public(s_i)))      # se (responder side: DH(e_r, s_i))
    st.mix_key_and_hash(psk)              # psk
    enc_p = st.encrypt_and_hash(payload)
    head = b"YL" + bytes([2, 2]) + struct.pack("<II", sender_index, receiver_index)
    body = head + er_pub + enc_p
    mac1 = hashlib.blake2s(body, digest_size=16, key=blake2s(b"mac1----", initiator_pub)).digest()
    return body + mac1 + b"\x00" * 16


def check_handshake():
    s_i, s_r, e_i, e_r, psk = key(0x10), key(0x40), key(0x70), key(0xA0), key(0xD0)
    payload1 = struct.pack("<QQ", 1_780_000_000_123_456_789, 0x0123_4567_89AB_CDEF)
    st, init = initiation(s_i, e_i, public(s_r), psk, payload1, 0x1122_3344)
    payload2 = struct.pack("<II", 0, 0)  # accepted
    resp = response(st, e_i, s_i, e_r, psk, payload2, 0x5566_7788, 0x1122_3344, public(s_i))
    k1, k2 = st.split()
    want_init = bytes.fromhex((DATA / "golden-init.hex").read_text().strip())
    want_resp = bytes.fromhex((DATA / "golden-response.hex").read_text().strip())
    want_keys = (DATA / "golden-keys.hex").read_text().split()
    ok = True
    for name, got, want in [
        ("initiation", init, want_init),
        ("response", resp, want_resp),
        ("key operator->robot", k1, bytes.fromhex(want_keys[0])),
        ("key robot->operator", k2, bytes.fromhex(want_keys[1])),
    ]:
        same = got == want
        ok &= same
        print(f"handshake {name}: {len(got)} bytes {'agree' if same else 'DIFFER'}")
        if not same:
            print(f"  python {got.hex()}\n  rust   {want.hex()}")
    return ok


LAYOUTS = {  # kind code: (name, direction, struct format of the body)
    1: ("Command", "l2r", "<IIQddq"),
    2: ("Stop", "l2r", "<QII"),
    3: ("Feedback", "r2l", "<IIQddd5dqII"),
    4: ("Ping", "both", "<q"),
    5: ("Pong", "both", "<qqq"),
    6: ("Health", "r2l", "<" + "IIII" * 6 + "IIIIIIIq" + "IIII"),
    7: ("Notice", "r2l", "<IIQq"),
}


def check_transport():
    l2r = bytes(range(32))
    r2l = bytes(0x80 + i for i in range(32))
    ok = True
    for line in (DATA / "golden-transport.txt").read_text().splitlines():
        name, hexed = line.split()
        d = bytes.fromhex(hexed)
        magic, version, dtype, receiver, counter, kind = struct.unpack_from("<2sBBIQB", d, 0)
        stamp = struct.unpack_from("<q", d, 24)[0]
        assert (magic, version, dtype) == (b"YL", 2, 4), (magic, version, dtype)
        assert d[17:24] == b"\x00" * 7
        kname, direction, fmt = LAYOUTS[kind]
        assert kname == name, (kname, name)
        body_len = struct.calcsize(fmt)
        assert len(d) == 32 + body_len + 16, (name, len(d))
        # The golden ping and pong travel operator -> robot (either way is allowed).
        k = l2r if direction in ("l2r", "both") else r2l
        plain = ChaCha20Poly1305(k).decrypt(nonce(counter), d[32:], d[:32])
        fields = struct.unpack(fmt, plain)
        print(f"transport {name}: receiver {receiver:#x} counter {counter} stamp {stamp} "
              f"body {fields}")
    return ok


def main():
    ok = check_handshake()
    ok &= check_transport()
    print("all golden vectors agree" if ok else "MISMATCH")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
