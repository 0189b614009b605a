"""A candump -l log writer that keeps what an error frame says.

python-can's `CanutilsLogWriter` writes every error frame as `20000080#` (CAN_ERR_FLAG | bus
error), whatever the frame reported, so a bus-off (class 0x040) or a controller warning
(0x004, data[1]) is lost in the log. This writer writes error frames as the kernel delivers
them: CAN_ERR_FLAG | the error class in the ID, the 8 data bytes, as candump -l does; other
frames exactly like python-can. can-utils (log2long, log2asc, canplayer) read it.
"""

from __future__ import annotations

from typing import Any, TextIO

import can
from can.io.canutils import CanutilsLogWriter

CAN_ERR_FLAG = 0x20000000
CAN_ERR_MASK = 0x1FFFFFFF


def candump_line(msg: can.Message, channel: str) -> str:
    """One candump -l line for an error frame: `(t) channel 2000CLAS#DATA`."""
    can_id = CAN_ERR_FLAG | (msg.arbitration_id & CAN_ERR_MASK)
    data = bytes(msg.data).ljust(8, b"\0")[:8].hex().upper()
    return f"({msg.timestamp:f}) {channel} {can_id:08X}#{data}\n"


class CandumpWriter(CanutilsLogWriter):
    """`can.Logger` for `.log` files, with error frames written as candump does."""

    def __init__(self, file: str | TextIO, channel: str = "vcan0", **kwargs: Any) -> None:
        super().__init__(file, channel=channel, **kwargs)
        self._channel = channel

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            super().on_message_received(msg)
            return
        channel = msg.channel if isinstance(msg.channel, str) else self._channel
        self.file.write(candump_line(msg, channel))
