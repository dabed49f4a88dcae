"""A Bota SensONE on a pseudo-terminal, byte for byte, so the real driver and parser run.

Like the sensor it reboots when the port is opened (prints ``App Init``), then streams binary
frames with its stored settings; it answers ``C`` / ``c,...`` / ``f,...`` / ``R`` with
``r,0,<cmd>,0`` and streams at the period the sinc length implies. The wrench is a known
function of the sensor's own time, so a test can check every reading. Faults: a corrupted CRC,
a lost byte, garbage between frames, unplug (the master closes, the port vanishes) and replug
(a new pty behind the same stable symlink, as udev re-creates ``/dev/serial/by-id`` links).

The error reply ``r,1,<cmd>,0`` for a value out of range is this emulator's assumption; Bota's
examples only show the success reply.
"""

from __future__ import annotations

import errno
import math
import os
import re
import select
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path
from typing import Self

from follower.sensors.bota_serial import (
    BAUD_CODES,
    MAX_SINC_LENGTH,
    SINC_PERIOD_S,
    SerialFrame,
    encode_frame,
)

Wrench = tuple[tuple[float, float, float], tuple[float, float, float]]

_COMMAND = re.compile(rb"[CR]|c,(\d),(\d),(\d),(\d)|f,(\d+),(\d),(\d),(\d)")
_COMMAND_START = re.compile(rb"[CRcf]")


def default_wrench(sensor_time_s: float) -> Wrench:
    """A slowly varying wrench a test can recompute from the reading's sensor time."""
    phase = 2.0 * math.pi * sensor_time_s
    force = (1.5 + 0.5 * math.sin(phase), -2.25 + 0.25 * math.cos(phase), 3.0 + 0.01 * sensor_time_s)
    torque = (0.05 * math.sin(0.5 * phase), -0.02 + 0.001 * sensor_time_s, 0.125 * math.cos(phase))
    return force, torque


class BotaEmulator:
    """Run with ``with BotaEmulator(tmp_path) as emu:`` and open ``emu.path``."""

    def __init__(
        self,
        directory: Path,
        wrench: Callable[[float], Wrench] = default_wrench,
        *,
        sinc_length: int = 512,
        start_timestamp_us: int = 1_000_000,
        temperature_c: float = 31.5,
        status: int = 0,
        boot_delay_s: float = 0.02,
        answer_commands: bool = True,
    ) -> None:
        self.path = str(Path(directory) / "usb-BotaSys_SensONE-if00-port0")
        """Stable path to open; points at whichever pty is plugged in."""
        self.wrench = wrench
        self.sinc_length = sinc_length
        self.temperature_c = temperature_c
        self.status = status
        self.boot_delay_s = boot_delay_s
        self.answer_commands = answer_commands
        self.commands: list[bytes] = []
        """Every configuration command received, in order."""
        self.boots = 0
        self.frames_sent = 0
        self.error: BaseException | None = None
        self.corrupted_timestamps_us: list[int] = []
        self.truncated_timestamps_us: list[int] = []
        self._timestamp_us = start_timestamp_us  # unbounded; the wire carries it mod 2**32
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._master: int | None = None
        self._thread: threading.Thread | None = None
        self._reset_link_state()
        self._corrupt_next = False
        self._drop_next = False
        self._garbage = b""

    # -- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> Self:
        self.plug()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def plug(self) -> None:
        """Connect a (new) device: a fresh pty behind the stable path."""
        master, slave = os.openpty()
        tty.setraw(slave)
        target = os.ttyname(slave)
        # Only the driver holds the slave open, so the master sees EIO until it opens the port:
        # that is how the emulator notices "port opened" and reboots, as the sensor does.
        os.close(slave)
        os.set_blocking(master, False)
        link = f"{self.path}.new"
        os.symlink(target, link)
        os.replace(link, self.path)  # atomic, like udev re-pointing a by-id link
        with self._lock:
            self._master = master
            self._reset_link_state()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="bota-emulator", daemon=True)
            self._thread.start()

    def unplug(self) -> None:
        """Pull the cable: the pty master closes and the port path disappears."""
        with self._lock:
            master, self._master = self._master, None
            self._reset_link_state()
        if master is not None:
            os.close(master)
        if os.path.lexists(self.path):
            os.unlink(self.path)

    replug = plug

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.unplug()
        if self.error is not None:
            raise RuntimeError("the Bota emulator thread failed") from self.error

    # -- faults ----------------------------------------------------------------------------

    def corrupt_next_crc(self) -> None:
        self._corrupt_next = True

    def drop_next_byte(self) -> None:
        """Lose one byte in the middle of the next frame, as a UART overrun does."""
        self._drop_next = True

    def insert_garbage(self, data: bytes) -> None:
        """Send ``data`` before the next frame (line noise, a stray boot message)."""
        with self._lock:
            self._garbage += data

    # -- the device ------------------------------------------------------------------------

    @property
    def period_us(self) -> int:
        return round(self.sinc_length * SINC_PERIOD_S * 1e6)

    def wrench_at(self, timestamp_us: int) -> Wrench:
        return self.wrench(timestamp_us / 1_000_000)

    def _reset_link_state(self) -> None:
        self._port_open = False
        self._streaming = False
        self._boot_at: float | None = None
        self._next_frame_at = 0.0
        self._rx = bytearray()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                with self._lock:
                    if self._master is not None:
                        self._step(self._master)
                    idle = not self._port_open
                time.sleep(0.002 if idle else 0.0005)  # nothing to serve until the port opens
        except BaseException as exc:  # noqa: BLE001 - surfaced by close(): a broken emulator fails the test
            self.error = exc

    def _step(self, master: int) -> None:
        now = time.monotonic()
        wait_s = min(0.001, max(self._next_frame_at - now, 0.0)) if self._streaming else 0.001
        select.select([master], [], [], wait_s)  # wait for commands, briefly: not past the next frame
        now = time.monotonic()
        try:
            data = os.read(master, 4096)
        except BlockingIOError:
            data = b""  # the port is open and nothing was sent (select may wake spuriously)
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            if self._port_open:  # EIO: nobody holds the port open any more, so power off
                self._reset_link_state()
            return
        if not self._port_open:
            self._power_on(now)
        self._rx += data
        if self._boot_at is not None and now >= self._boot_at:
            self._boot_at = None
            self.boots += 1
            self._write(master, b"\r\nApp Init\r\n")
            self._streaming = True
            self._next_frame_at = now
        self._handle_commands(master)
        period_s = self.period_us / 1e6
        if self._streaming and now - self._next_frame_at > 5 * period_s:  # stalled (a busy test machine): no burst
            self._next_frame_at = now
        while self._streaming and now >= self._next_frame_at:  # the frames due, a late one at once after the other
            self._send_frame(master)
            self._next_frame_at += period_s

    def _power_on(self, now: float) -> None:
        self._port_open = True
        self._boot_at = now + self.boot_delay_s  # after pyserial's open() has flushed input
        self._rx.clear()

    def _handle_commands(self, master: int) -> None:
        while self._rx:
            start = _COMMAND_START.search(self._rx)
            if start is None:
                self._rx.clear()
                return
            del self._rx[: start.start()]
            match = _COMMAND.match(bytes(self._rx))  # a copy: the buffer is trimmed below
            if match is None:
                if len(self._rx) > 32:  # not a command after all
                    del self._rx[:1]
                    continue
                return  # wait for the rest of it
            command = bytes(match.group(0))
            del self._rx[: match.end()]
            self.commands.append(command)
            if self.answer_commands:
                self._execute(master, command, match)

    def _execute(self, master: int, command: bytes, match: re.Match[bytes]) -> None:
        letter = command[:1]
        ok = True
        if letter == b"C":
            self._streaming = False
        elif letter == b"R":
            self._streaming = True
            self._next_frame_at = time.monotonic()
        elif letter == b"c":
            ok = int(match.group(3)) == 0 and int(match.group(4)) in BAUD_CODES.values()
        elif letter == b"f":
            sinc = int(match.group(5))
            ok = 1 <= sinc <= MAX_SINC_LENGTH
            if ok:
                self.sinc_length = sinc
        code = 0 if ok else 1
        self._write(master, b"r,%d,%s,0" % (code, letter))

    def _send_frame(self, master: int) -> None:
        timestamp_us = self._timestamp_us
        self._timestamp_us += self.period_us
        force, torque = self.wrench_at(timestamp_us)
        frame = encode_frame(
            SerialFrame(self.status, force, torque, timestamp_us & 0xFFFFFFFF, self.temperature_c)
        )
        if self._corrupt_next:
            self._corrupt_next = False
            self.corrupted_timestamps_us.append(timestamp_us)
            frame = frame[:-2] + bytes([frame[-2] ^ 0xFF, frame[-1] ^ 0xFF])
        if self._drop_next:
            self._drop_next = False
            self.truncated_timestamps_us.append(timestamp_us)
            frame = frame[:17] + frame[18:]
        garbage, self._garbage = self._garbage, b""
        self._write(master, garbage + frame)
        self.frames_sent += 1

    def _write(self, master: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                written = os.write(master, view)
            except BlockingIOError:
                return  # nobody reads: the sensor's UART does not wait either
            except OSError as exc:
                if exc.errno == errno.EIO:
                    return
                raise
            view = view[written:]
