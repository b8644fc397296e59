"""A per-run key shared by the run's learner and its supervisor, and the MAC it puts on Commands (pure).

Why: a Command's ``sender`` is a plain string, so anyone who can see the bus can copy the
learner's identity and run id into a Command of their own, and the supervisor would count it
as the learner's step. When the learner fetches the run's config it runs an (unauthenticated)
Diffie-Hellman with the supervisor over the RFC 3526 2048-bit MODP group, and every Command it
publishes for the run carries an HMAC under the key both ends derive: a sniffer who copies
identity strings cannot compute that key, so its copies fail to verify. An *active* attacker who
speaks the protocol first (fetches the config as if it were the learner) is not stopped here;
that is the router's access control's job (the lab profile).

Actuation gets the same key from the supervisor by a Diffie-Hellman of its own, the key wrapped
(XOR) with a hash of that exchange's secret (``wrap``/``unwrap``).

No crypto library: ``secrets`` for the private exponents, ``hashlib``/``hmac`` for the rest, and
msgspec's msgpack for the canonical bytes of the fields a MAC covers.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

import msgspec

# RFC 3526, section 3: the 2048-bit MODP group (group 14), a safe prime; the generator is 2
P = int(
    "FFFFFFFFFFFFFFFFC90FDAA22168C234C4C6628B80DC1CD129024E088A67CC74"
    "020BBEA63B139B22514A08798E3404DDEF9519B3CD3A431B302B0A6DF25F1437"
    "4FE1356D6D51C245E485B576625E7EC6F44C42E9A637ED6B0BFF5CB6F406B7ED"
    "EE386BFB5A899FA5AE9F24117C4B1FE649286651ECE45B3DC2007CB8A163BF05"
    "98DA48361C55D39A69163FA8FD24CF5F83655D23DCA3AD961C62F356208552BB"
    "9ED529077096966D670C354E4ABC9804F1746C08CA18217C32905E462E36CE3B"
    "E39E772C180E86039B2783A2EC07A28FB5C55DF06F4C52C9DE2BCBF695581718"
    "3995497CEA956AE515D2261898FA051015728E5A8AACAA68FFFFFFFFFFFFFFFF",
    16,
)
G = 2
_P_BYTES = (P.bit_length() + 7) // 8
KEY_BYTES = 32
EXPONENT_BITS = 320
MAC_BYTES = 16  # truncated HMAC-SHA256: 128 bits are far beyond what a forger can guess at bus rates
_KDF_LABEL = b"softstewart run key v1"
_MAC_LABEL = b"softstewart command mac v1"


class KeyPair:
    """One side's ephemeral Diffie-Hellman pair: a fresh private exponent, ``public`` (g^x mod p) as hex.

    The exponent has ``EXPONENT_BITS`` bits, the size RFC 3526 (section 8) gives for this group's strength,
    rather than the full 2048: a full one costs several times the work, in the supervisor's own loop.
    """

    __slots__ = ("private", "public")

    def __init__(self, private: int | None = None):
        self.private = secrets.randbits(EXPONENT_BITS) | (1 << (EXPONENT_BITS - 1)) if private is None else private
        self.public = format(pow(G, self.private, P), "x")

    def __repr__(self) -> str:
        return f"KeyPair(public={self.public[:16]}...)"


def _peer(peer_public_hex: str) -> int:
    if not isinstance(peer_public_hex, str) or not 0 < len(peer_public_hex) <= 2 * _P_BYTES:
        raise ValueError("a Diffie-Hellman public key is a hex string of at most 2048 bits")
    try:
        y = int(peer_public_hex, 16)
    except ValueError:
        raise ValueError("a Diffie-Hellman public key is a hex string") from None
    if not 2 <= y <= P - 2:
        raise ValueError("a Diffie-Hellman public key must lie in [2, p-2]")
    return y


def _field(b: bytes) -> bytes:
    return len(b).to_bytes(4, "big") + b


def derive(pair: KeyPair, peer_public_hex: str, run_id: str, learner: str) -> bytes:
    """The run's key: sha256 over the shared secret, the run id and the learner identity.

    Both ends get the same key; raises ValueError for a peer public outside [2, p-2] (or not hex).
    """
    secret = pow(_peer(peer_public_hex), pair.private, P).to_bytes(_P_BYTES, "big")
    h = hashlib.sha256(_KDF_LABEL)
    for part in (secret, run_id.encode(), learner.encode()):
        h.update(_field(part))
    return h.digest()


def _covered(cmd) -> bytes:
    """The canonical bytes a Command's MAC covers: every field but ``mac`` and ``stamp_ns`` (``obs`` included)."""
    return msgspec.msgpack.encode([
        int(cmd.seq), [float(v) for v in cmd.action], str(cmd.source), int(cmd.state_seq),
        int(cmd.state_capture_ns), str(cmd.run_id), str(cmd.sender), [float(v) for v in cmd.obs],
    ])


def mac(key: bytes, cmd) -> str:
    return hmac.new(key, _MAC_LABEL + _covered(cmd), hashlib.sha256).digest()[:MAC_BYTES].hex()


def seal(key: bytes, cmd):
    """``cmd`` with its ``mac`` set under ``key``."""
    return msgspec.structs.replace(cmd, mac=mac(key, cmd))


def verify(key: bytes, cmd) -> bool:
    """``cmd`` carries the MAC ``key`` gives it (constant-time comparison)."""
    got = cmd.mac if isinstance(cmd.mac, str) else ""
    try:
        want = mac(key, cmd)
    except (TypeError, ValueError, OverflowError):  # a field no honest sender writes (a seq beyond msgpack's ints)
        return False
    return hmac.compare_digest(got.encode(), want.encode())


def wrap(key: bytes, wrapping: bytes) -> str:
    """``key`` XOR a sha256 of ``wrapping`` (a DH shared key), as hex; ``unwrap`` undoes it."""
    pad = hashlib.sha256(b"softstewart key wrap v1" + wrapping).digest()
    return bytes(a ^ b for a, b in zip(key, pad, strict=True)).hex()


def unwrap(wrapped_hex: str, wrapping: bytes) -> bytes:
    raw = bytes.fromhex(wrapped_hex)
    if len(raw) != KEY_BYTES:
        raise ValueError(f"a wrapped run key is {KEY_BYTES} bytes")
    pad = hashlib.sha256(b"softstewart key wrap v1" + wrapping).digest()
    return bytes(a ^ b for a, b in zip(raw, pad, strict=True))
