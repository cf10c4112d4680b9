"""One UDP datagram -> the MAVLink messages in it. Pure: bytes in, messages out.

Each datagram is parsed on its own, so a truncated or garbage datagram cannot swallow the
valid packets after it (pymavlink's stream parser would wait for the length the garbage
header claims and then drop everything in it).
"""

from __future__ import annotations

import logging
from typing import Any

from services.mavlink_common import mavlink2

log = logging.getLogger("safefollow.localisation.mavlink")


class DatagramParser:
    """Parses one UDP datagram at a time with pymavlink's robust parser; bytes left over at the
    end of a datagram (a truncated or garbage packet) are dropped, never joined to the next.

    ``bad_data``: BAD_DATA pieces (bad prefix, CRC, unknown id); ``truncated``: datagrams that
    ended inside a packet.
    """

    def __init__(self) -> None:
        self._mav = self._new()
        self.bad_data = 0
        self.truncated = 0
        self.errors = 0

    @staticmethod
    def _new() -> mavlink2.MAVLink:
        mav = mavlink2.MAVLink(None)
        mav.robust_parsing = True
        return mav

    def parse(self, datagram: bytes) -> list[Any]:
        try:
            msgs = self._mav.parse_buffer(datagram) or []
        except Exception as exc:  # robust parsing should not raise; never let it through
            self.errors += 1
            log.debug("parser raised %r", exc)
            msgs = []
        if self._mav.buf_len() > 0:
            self.truncated += 1
            self._mav = self._new()  # public API only: a fresh parser drops the partial packet
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                good.append(m)
        return good
