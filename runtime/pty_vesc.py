"""A virtual VESC on a pseudo-terminal: the simulator's motor controller, and the far end of the
serial port in the benchmarks and the tests."""

from __future__ import annotations

import os
import select
import threading
import time

from runtime.vesc_protocol import (
    FW_VERSION,
    GET_APPCONF,
    GET_VALUES,
    AppTimeout,
    Firmware,
    Request,
    Values,
    decode,
    encode_reply,
)

APPCONF_SIGNATURE = 982638166  # firmware 6.x's layout signature (any value: edge-run reads the prefix)


class PtyVesc:
    """The VESC's end of a pseudo-terminal. The runtime opens `port` like the real serial
    device; this side decodes every packet (`runtime.vesc_protocol`) and calls `on_message`
    with each message from the reader thread. It answers requests as firmware 6.02 with a
    250 ms timeout would: `values`, `firmware` and `app_timeout` are what it says (None: no
    answer). As a context manager: the pty opens and the reader starts on entry, both close on
    exit."""

    def __init__(self, on_message=None):
        self.on_message = on_message
        self.values: Values | None = Values()
        self.firmware: Firmware | None = Firmware(6, 2, "virtual")
        self.app_timeout: AppTimeout | None = AppTimeout(250, 2.0, APPCONF_SIGNATURE)
        self._running = False
        self.port = ""

    def __enter__(self) -> PtyVesc:
        self.master, self._slave = os.openpty()  # the slave stays open: no EOF between openings
        os.set_blocking(self.master, False)  # a reply nobody reads is dropped, never waited on
        self.port = os.ttyname(self._slave)
        self._running = True
        self._thread = threading.Thread(target=self._read, name="pty-vesc", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._running = False
        self._thread.join()  # before the descriptors close: a closed number is soon reused
        os.close(self._slave)
        os.close(self.master)

    def _read(self) -> None:
        buffer = b""
        while self._running:
            try:
                if not select.select([self.master], [], [], 0.05)[0]:
                    continue
                chunk = os.read(self.master, 4096)
            except OSError:
                time.sleep(0.005)
                continue
            messages, used = decode(buffer + chunk)
            buffer = (buffer + chunk)[used:]
            for message in messages:
                if isinstance(message, Request):
                    self._answer(message.message_id)
                if self.on_message is not None:
                    self.on_message(message)

    def _answer(self, message_id: int) -> None:
        reply = {GET_VALUES: self.values, FW_VERSION: self.firmware, GET_APPCONF: self.app_timeout}.get(
            message_id
        )
        if reply is not None:
            try:
                os.write(self.master, encode_reply(reply))
            except OSError:
                pass  # closing
