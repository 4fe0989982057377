"""The input-log writer: header at once, batches, close, a bound, and a truncated file's prefix."""

from __future__ import annotations

from pathlib import Path

from conga import input_record as ir
from services.common.input_log import InputLog, path_for, read

HEADER = ir.Header(version=ir.FORMAT_VERSION, role="agent", process="robot_agent_r0",
                   clock="lockstep", robot_id="r0")  # fmt: skip


def odom(k: int) -> ir.AgentOdometry:
    return ir.AgentOdometry(stamp_ns=k, x_m=k * 0.1, y_m=-k / 3, theta_rad=0.01 * k, epoch=0)


def test_the_header_is_written_at_once_and_records_in_batches(tmp_path: Path) -> None:
    path = path_for(tmp_path, "robot_agent_r0")
    assert path == tmp_path / "inputs" / "robot_agent_r0.msgpack"
    log = InputLog(path, HEADER, batch=4)
    assert read(path) == ([HEADER], 0)  # a log that exists names its writer
    for k in range(3):
        log.add(odom(k))
    assert read(path) == ([HEADER], 0)  # queued, not written: no I/O per record
    log.add(odom(3))
    assert read(path)[0] == [HEADER, *map(odom, range(4))]
    log.add(odom(4))
    log.close()
    log.close()  # a second close is a no-op
    assert read(path) == ([HEADER, *map(odom, range(5))], 0)
    assert log.records == 6


def test_a_truncated_log_reads_its_prefix(tmp_path: Path) -> None:
    path = tmp_path / "a.msgpack"
    log = InputLog(path, HEADER, batch=1)
    for k in range(10):
        log.add(odom(k))
    log.close()
    data = path.read_bytes()
    for cut in (1, 7, 20):  # the writer died in the middle of its last write
        path.write_bytes(data[:-cut])
        records, torn = read(path)
        assert records == [HEADER, *map(odom, range(9))]
        assert torn == len(ir.encode([odom(9)])) - cut


def test_the_log_is_bounded(tmp_path: Path) -> None:
    path = tmp_path / "a.msgpack"
    one = len(ir.encode([odom(1)]))
    log = InputLog(path, HEADER, batch=1, max_bytes=len(ir.encode([HEADER])) + 3 * one)
    for k in range(10):
        log.add(odom(k))
    log.close()
    assert log.full
    assert read(path) == ([HEADER, *map(odom, range(3))], 0)  # what fitted, all readable
