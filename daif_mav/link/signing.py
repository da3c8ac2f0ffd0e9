"""MAVLink 2 signing: loading keys (64 hex digits or a 0600 key file) and a signature check
that verifies the MAC before it trusts a frame's timestamp.

pymavlink 2.4.50's ``MAVLink.check_signature`` records a frame's timestamp for its stream
*before* checking the MAC: one forged frame with a huge timestamp then makes every genuine
frame of that stream look replayed (a denial of service by anyone on the link).
:class:`SigningMAVLink` checks the MAC first and says why a frame was refused.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import stat

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_HEX64 = re.compile(r"[0-9a-fA-F]{64}")
#: pymavlink's rule: a new stream may start at most 60 s (in 10 us units) behind our timestamp
NEW_STREAM_WINDOW = 6000 * 1000


class SigningKeyError(ValueError):
    """A key that cannot be used; the message never contains key material."""


def load_signing_key(value: str) -> bytes:
    """32 key bytes from 64 hex digits, or from a key file (hex text or 32 raw bytes) that only
    its owner may read (mode 0600 or stricter). Raises :class:`SigningKeyError` (one line)."""
    text = value.strip()
    if _HEX64.fullmatch(text):
        return bytes.fromhex(text)
    if not os.path.isfile(value):
        raise SigningKeyError("expected 64 hex digits or the path of a key file "
                              "(the value given is neither; it is not shown)")
    mode = stat.S_IMODE(os.stat(value).st_mode)
    if mode & 0o077:
        raise SigningKeyError(f"key file {value} has mode {mode:04o}: others may read it; "
                              f"run chmod 600 {value}")
    try:
        with open(value, "rb") as fh:
            data = fh.read(1024)
    except OSError as exc:
        raise SigningKeyError(f"key file {value}: {exc.strerror}") from None
    if len(data) == 32:
        return data
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        text = ""
    if _HEX64.fullmatch(text):
        return bytes.fromhex(text)
    raise SigningKeyError(f"key file {value} must hold 64 hex digits or 32 bytes")


def key_id(key: bytes) -> str:
    """A short fingerprint to tell keys apart in logs (not the key, not reversible)."""
    return hashlib.sha256(b"daif-mav key id" + key).hexdigest()[:8]


class SigningMAVLink(mavlink.MAVLink):
    """The pymavlink parser with a signature check that verifies the MAC before the timestamp
    and remembers why it refused frames, in order (``rejects``: 'unsigned' | 'bad_mac' |
    'replayed'; the reader pops them)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.rejects: list[str] = []

    def decode(self, msgbuf):
        n = len(self.rejects)
        try:
            return super().decode(msgbuf)
        except mavlink.MAVError as exc:
            if "signature" in str(exc) and len(self.rejects) == n:
                self.rejects.append("unsigned")
            raise

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        s = self.signing
        mac = hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(mac, bytes(msgbuf[-6:])):
            self.rejects.append("bad_mac")
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = s.stream_timestamps.get(stream)
        if (timestamp <= last) if last is not None else (timestamp + NEW_STREAM_WINDOW < s.timestamp):
            self.rejects.append("replayed")
            return False
        s.stream_timestamps[stream] = timestamp
        s.timestamp = max(s.timestamp, timestamp)
        return True
