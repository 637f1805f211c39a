"""Protocol errors, in two kinds (as in h11).

* :class:`LocalProtocolError`: this program misused the API (built a frame with NaN,
  asked for a frame kind the wire format does not have, fed data after end of stream).
* :class:`RemoteProtocolError`: the peer sent something wrong (bytes that do not decode,
  a non-finite value, a big-endian stream, a mismatched hello, a bad CRC).

Both subclass :class:`ValueError`, so callers that only know built-ins still catch them.
Every remote error carries a short machine-readable ``code`` (``"byte_order"``,
``"non_finite"``, ``"crc"``, ...) so that shells and tests can react without parsing
the message; the message itself says what was received, what was expected and what to do.
"""

from __future__ import annotations


class ProtocolError(ValueError):
    """Base of every error the protocol package raises."""

    code: str = "protocol"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code


class LocalProtocolError(ProtocolError):
    """This program used the protocol API wrongly; fix the calling code or its config."""

    code = "local"


class RemoteProtocolError(ProtocolError):
    """The peer sent bytes that violate the protocol; the connection should be closed."""

    code = "remote"


# Remote error codes, one per distinct diagnosis. Kept as constants so that the plant,
# the controller and the fault suite name the same thing the same way.
NON_FINITE = "non_finite"
BYTE_ORDER = "byte_order"
IMPLAUSIBLE = "implausible"
TRUNCATED = "truncated"
BAD_MAGIC = "bad_magic"
BAD_VERSION = "bad_version"
BAD_KIND = "bad_kind"
BAD_LENGTH = "bad_length"
CRC = "crc"
MISMATCH = "mismatch"
REFUSED = "refused"
