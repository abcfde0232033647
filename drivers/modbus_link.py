"""A Modbus RTU line shared by several drives (pymodbus underneath): one exchange at a time,
retried, drained after a missed answer, with an urgent gate so that an e-stop's exchanges go
before the control loop's. It carries register words and knows nothing of what they mean
(sc040b.py is the map, motors.py the joint-level interface that checks every write)."""

from __future__ import annotations

import contextlib
import threading
import time

from drivers.config import MotorConfig


class MotorError(RuntimeError):
    """A refused command (never sent) or a failed exchange."""

    def __init__(self, code: str, message: str, slave: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.slave = slave


class MotorFault(MotorError):
    """A drive that stopped answering: the bus must not be trusted for motion."""


def _rtu_client(port: str, cfg: MotorConfig):
    """Modbus RTU on a serial device, or RTU frames over TCP for `socket://host:port` (a
    serial-to-Ethernet bridge, or the simulated device in another container)."""
    if port.startswith("socket://"):
        from pymodbus import FramerType
        from pymodbus.client import ModbusTcpClient

        host, _, tcp_port = port.removeprefix("socket://").rpartition(":")
        if not host or not tcp_port.isdigit():
            raise MotorFault("NO_BUS", f"bad Modbus URL {port!r}: use socket://HOST:PORT")
        return ModbusTcpClient(host, port=int(tcp_port), framer=FramerType.RTU, timeout=cfg.timeout_s, retries=0)
    from pymodbus.client import ModbusSerialClient

    return ModbusSerialClient(
        port,
        baudrate=cfg.baudrate,
        parity=cfg.parity,
        bytesize=cfg.bytesize,
        stopbits=cfg.stopbits,
        timeout=cfg.timeout_s,
        retries=0,  # retried here, where we know what is safe
    )


class ModbusLink:
    """One RTU line: register reads and writes by address, a raw broadcast, the urgent gate."""

    def __init__(self, port: str, cfg: MotorConfig) -> None:
        self.cfg = cfg
        self.port = port
        self.client = _rtu_client(port, cfg)
        self._line = threading.Lock()
        # An e-stop's exchanges go first: Python's locks are not fair, and a control loop that
        # releases and re-takes the line between exchanges could keep an e-stop waiting for many.
        self._gate = threading.Condition()
        self._urgent_owner: int | None = None  # the thread whose exchanges go first
        self.line_dirty = False  # an answer was missed: a late one may still be on its way
        self.line_taken: float | None = None  # when the last broadcast had the line (wall clock)

    def connect(self) -> None:
        if not self.client.connect():
            raise MotorFault("NO_BUS", f"cannot open the Modbus port {self.port}")

    def close(self) -> None:
        self.client.close()

    def read(self, slave: int, address: int, count: int, what: str) -> list[int]:
        """count holding registers from address; the answer must hold exactly count."""
        rr = self._exchange(
            slave, what, lambda: self.client.read_holding_registers(address, count=count, device_id=slave), words=count
        )
        return list(rr.registers)

    def write(self, slave: int, address: int, words: list[int], what: str) -> None:
        """Registers from address (absolute values only: the exchange is retried)."""
        self._exchange(slave, what, lambda: self.client.write_registers(address, words, device_id=slave))

    def broadcast(self, frame: bytes) -> float | None:
        """A raw RTU frame to Modbus id 0 (every drive, none answers). Returns when it was
        sent (wall clock, the logs' clock), None if it was not."""
        # Written as raw bytes: pymodbus's client waits out its timeout for the answer a
        # broadcast never gets (no_response_expected notwithstanding, 3.16).
        with self._line:
            self.line_taken = time.time()
            try:
                line = self.client.socket
                if hasattr(line, "sendall"):  # RTU over TCP
                    line.sendall(frame)
                else:
                    line.write(frame)
                    line.flush()
            except Exception:  # noqa: BLE001 - the caller's per-drive read-back is the guarantee
                return None
            told = time.time()
            time.sleep(3.5 * 11 / self.cfg.baudrate)  # the RTU silent interval before the next frame
        return told

    def _exchange(self, slave: int, what: str, fn, words: int | None = None):
        """One request and its answer, retried; one at a time on the line (the lock lets an
        e-stop from another thread in between two exchanges of the control loop).

        RTU answers carry no transaction id: an answer that comes after its request's
        timeout would be read as the next request's (seen under load: a one-register answer
        taken for a four-register read, which crashed the motor service). So after a missed
        or malformed answer the line is drained for one timeout before the next request
        (`_drain`), and a read's answer must hold the `words` registers asked for."""
        last = None
        for _ in range(self.cfg.retries + 1):
            self._wait_for_urgent()
            if self.line_dirty and self._urgent_owner != threading.get_ident():
                self._drain()  # (an e-stop's exchanges do not wait: their writes are re-checked)
            try:
                with self._line:
                    rr = fn()
            except Exception as exc:  # pymodbus raises ModbusIOException & co. on timeouts
                last = f"{type(exc).__name__}: {exc}"
                self.line_dirty = True
                continue
            if rr.isError():
                raise MotorError("MODBUS_EXCEPTION", f"slave {slave} refused {what}: {rr}", slave)
            got = len(getattr(rr, "registers", ()))
            if words is not None and got != words:
                last = f"answer with {got} registers, {words} asked"
                self.line_dirty = True
                continue
            return rr
        raise MotorFault("NO_ANSWER", f"slave {slave} did not answer {what} ({last})", slave)

    def _drain(self) -> None:
        """Wait one answer timeout, then discard whatever the line delivered meanwhile: a
        late answer to a request already given up on. The line lock is not held while
        waiting (an e-stop may use the line)."""
        time.sleep(self.cfg.timeout_s)
        with self._line:
            self.line_dirty = False
            sock = getattr(self.client, "socket", None)
            if sock is None:
                return
            if hasattr(sock, "reset_input_buffer"):  # pyserial
                with contextlib.suppress(Exception):
                    sock.reset_input_buffer()
                return
            previous = sock.gettimeout()  # a TCP bridge: read until nothing is waiting
            try:
                sock.settimeout(0.0)
                for _ in range(1024):  # bounded: at most 4 MB of stale bytes
                    if not sock.recv(4096):
                        break
            except OSError:
                pass
            finally:
                with contextlib.suppress(OSError):
                    sock.settimeout(previous)

    def _await_turn(self, me: int) -> None:
        """With the gate held: wait while another thread's e-stop exchanges are in progress."""
        while self._urgent_owner is not None and self._urgent_owner != me:
            self._gate.wait(0.05)

    def _wait_for_urgent(self) -> None:
        with self._gate:
            self._await_turn(threading.get_ident())

    @contextlib.contextmanager
    def urgent(self):
        """This thread's exchanges go first until the block ends (re-entrant in one thread)."""
        me = threading.get_ident()
        with self._gate:
            nested = self._urgent_owner == me
            self._await_turn(me)
            self._urgent_owner = me
        try:
            yield
        finally:
            if not nested:
                with self._gate:
                    self._urgent_owner = None
                    self._gate.notify_all()
