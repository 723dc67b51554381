"""The AlazarTech driver against the fake ATS-SDK C boundary (tests/fake_atsapi.py): the board's
configuration with the SDK's constants, NPT buffers in order with their data and trigger times,
the ring reused, overflow with its lost records, timeouts, SDK errors as one-line faults, and a
missing library."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import mmap
import tomllib
from collections.abc import Iterator

import numpy as np
import pytest

from fake_atsapi import HANDLE, FakeAtsApi, backend, ramp
from octbot import config
from octbot.config import AlazarBackend
from octbot.hw.alazar import AlazarDigitizer, check
from octbot.hw.protocols import DeviceFault

# the [rig.digitizer] section for configs/rig.toml (the integrator's): it must load
RIG_TOML = """
[rig.digitizer]
kind = "alazar"
library = "libATSApi.so"          # ATS-SDK's shared library (AlazarTech's installer; not on PyPI)
system_id = 1                     # a lone board: system 1, board 1 (ATS-SDK guide)
board_id = 1
channel = "A"                     # the balanced receiver's output
input_range_mv = 400              # ATS9360/ATS9373: ±400 mV only (50 Ω, DC)
samples_per_record = 2816         # 22 × 128 ≥ the 2752 processed (SPEC §1): the board's multiple
records_per_buffer = 640          # one B-scan period: 512 + 128 flyback A-scans (SPEC §1)
buffers = 16                      # ring: 16 × 6.4 ms ≈ 100 ms of host stall absorbed (assumed)
trigger_range = "TTL"             # the Axsun sweep trigger as TTL (assumed; not checked)
trigger_slope = "positive"
trigger_level_code = 150          # ≈ +17 % of full scale (assumed; 128 = 0 V, 255 = +full)
trigger_delay_samples = 0         # records start at the trigger (assumed)
ascan_rate_hz = 100000.0          # 100 kHz sweep (SPEC §1)
ignore_bad_clock_good_s = 0.0     # AlazarOCTIgnoreBadClock off (the k-clock's gaps NOT FOUND)
ignore_bad_clock_bad_s = 0.0
timeout_s = 1.0                   # no buffer for 1 s (≈150 B-scans): the source is off
"""

BACKEND = backend()
RECORD_S = 1 / BACKEND.ascan_rate_hz


@pytest.fixture
def api() -> Iterator[FakeAtsApi]:
    board = FakeAtsApi()
    yield board
    assert board.errors == []  # nothing raised inside the fake's callbacks
    assert board.undeclared() == []  # every function called was declared as AlazarApi.h has it


def _digitizer(api: FakeAtsApi, **changes: object) -> AlazarDigitizer:
    return AlazarDigitizer(dataclasses.replace(BACKEND, **changes), api.clock, library=api)


def test_the_board_is_configured_with_the_sdk_constants(api: FakeAtsApi) -> None:
    dig = _digitizer(api)
    dig.start()
    names = [n for n, _ in api.calls if n != "AlazarErrorToText"]
    assert names == [
        "AlazarGetBoardBySystemID", "AlazarGetBoardKind", "AlazarGetChannelInfo",
        "AlazarSetCaptureClock", "AlazarInputControlEx", "AlazarSetTriggerOperation",
        "AlazarSetExternalTrigger", "AlazarSetTriggerDelay", "AlazarSetTriggerTimeOut",
        "AlazarSetRecordSize", "AlazarBeforeAsyncRead",
        *["AlazarPostAsyncBuffer"] * 4, "AlazarStartCapture",
    ]  # fmt: skip
    h = HANDLE  # the full 64-bit handle came through (restype void *)
    assert api.called("AlazarGetBoardBySystemID") == [(1, 1)]
    # FAST_EXTERNAL_CLOCK 0x2, SAMPLE_RATE_USER_DEF 0x40, CLOCK_EDGE_RISING 0, no decimation
    assert api.called("AlazarSetCaptureClock") == [(h, 0x2, 0x40, 0, 0)]
    # CHANNEL_A 1, DC_COUPLING 2, INPUT_RANGE_PM_400_MV 7, IMPEDANCE_50_OHM 2
    assert api.called("AlazarInputControlEx") == [(h, 1, 2, 7, 2)]
    # TRIG_ENGINE_OP_J; J: TRIG_EXTERNAL, positive, level 150; K: TRIG_DISABLE
    assert api.called("AlazarSetTriggerOperation") == [(h, 0, 0, 2, 1, 150, 1, 3, 1, 128)]
    assert api.called("AlazarSetExternalTrigger") == [(h, 2, 2)]  # DC, ETR_TTL
    assert api.called("AlazarSetTriggerDelay") == [(h, 16)]
    assert api.called("AlazarSetTriggerTimeOut") == [(h, 0)]  # never trigger by itself
    assert api.called("AlazarSetRecordSize") == [(h, 0, 256)]
    # ADMA_NPT 0x200 | ADMA_EXTERNAL_STARTCAPTURE 0x1, records until aborted
    assert api.called("AlazarBeforeAsyncRead") == [(h, 1, 0, 256, 64, 0x7FFFFFFF, 0x201)]
    posts = api.called("AlazarPostAsyncBuffer")
    assert all(size == 64 * 256 * 2 for _, _, size in posts)
    assert len({addr for _, addr, _ in posts}) == 4
    assert all(addr % mmap.PAGESIZE == 0 for _, addr, _ in posts)
    assert dig.model == "ATS9360" and dig.bits_per_sample == 12
    dig.stop()
    assert api.called("AlazarAbortAsyncRead") == [(h,)] and not api.acquiring


def test_buffers_come_in_order_with_their_data_and_trigger_times(api: FakeAtsApi) -> None:
    dig = _digitizer(api)
    with dig:
        got = [dig.read(0.5) for _ in range(3 * BACKEND.buffers)]  # the ring goes round 3 times
        assert api.buffers_posted == BACKEND.buffers  # each one posted back
    for i, buf in enumerate(got):
        assert buf.seq == i and buf.first_record == 64 * i
        assert buf.data.shape == (64, 256) and buf.data.dtype.name == "uint16"
        # the 12-bit codes, shifted down from the upper bits of the sample words
        assert (buf.data == ramp(buf.first_record, 64, 256)).all()
        # late (never early) by the last record's 256 samples at 800 MS/s, 0.32 µs
        late_s = buf.t_s - api.trigger_time(buf.first_record)
        assert 0 <= late_s < 1e-6
        assert buf.t_host_s >= buf.t_s + 63 * RECORD_S - 1e-9  # after its last record
    posts = api.called("AlazarPostAsyncBuffer")
    assert len(posts) == 4 + 12 and len({addr for _, addr, _ in posts}) == 4
    assert [a for _, a, _ in posts[4:8]] == [a for _, a, _ in posts[:4]]  # oldest first again
    assert dig.lost_records == 0


def test_a_buffer_taken_late_keeps_its_trigger_time(api: FakeAtsApi) -> None:
    with _digitizer(api) as dig:
        for _ in range(3):
            dig.read(0.5)
        api.advance(0.002)  # the host busy for 2 ms: 3 buffers complete before it waits again
        late = dig.read(0.5)
    assert late.t_host_s - api.trigger_time(late.first_record) > 1.5e-3
    assert 0 <= late.t_s - api.trigger_time(late.first_record) < 1e-6


def test_an_overflow_is_a_fault_with_the_records_lost(api: FakeAtsApi) -> None:
    dig = _digitizer(api)
    dig.start()
    dig.read(0.5)
    api.advance(0.05)  # 50 ms without a read: 4 buffers + 256 records of FIFO hold 5.4 ms
    delivered = 1
    with pytest.raises(DeviceFault, match="overflow") as err:
        while True:  # the buffers already full still come, then the overflow
            dig.read(0.5)
            delivered += 1
    # the buffers full at the overflow, and then the FIFO's 256 records in the buffers posted back
    assert delivered == 1 + BACKEND.buffers + 256 // 64
    truth = api.triggers_by(api.clock.now()) - api.records_delivered
    assert truth > 4000 and abs(dig.lost_records - truth) <= 1
    assert f"≈{dig.lost_records} records lost" in str(err.value)
    assert "\n" not in str(err.value)
    assert not api.acquiring  # aborted
    with pytest.raises(DeviceFault, match="not acquiring"):
        dig.read(0.5)
    dig.start()  # re-armed: a new stream
    again = dig.read(0.5)
    assert again.seq == 0 and again.first_record == 0 and (again.data == ramp(0, 64, 256)).all()
    dig.stop()


def test_no_trigger_or_k_clock_times_out_naming_them(api: FakeAtsApi) -> None:
    api.set_sweeping(False)
    dig = _digitizer(api)
    dig.start()
    t0 = api.clock.now()
    with pytest.raises(DeviceFault, match=r"no buffer within 0\.2 s: no sweep trigger .*k-clock"):
        dig.read(0.2)
    assert api.clock.now() == pytest.approx(t0 + 0.2)  # it waited its timeout
    api.set_sweeping(True)  # still armed: the sweeps come back
    buf = dig.read(0.2)
    assert buf.seq == 0 and (buf.data == ramp(0, 64, 256)).all()
    dig.stop()


def test_a_missing_library_is_one_clear_line() -> None:
    backend = dataclasses.replace(BACKEND, library="/nonexistent/libATSApi.so")
    clock = FakeAtsApi().clock
    with pytest.raises(DeviceFault) as err:
        AlazarDigitizer(backend, clock)
    text = str(err.value)
    assert text.startswith(
        "alazar: cannot load /nonexistent/libATSApi.so (install AlazarTech's ATS-SDK"
    )
    assert "\n" not in text and "No such file" in text
    with pytest.raises(DeviceFault, match="cannot load"):
        asyncio.run(check(backend, clock))


def test_a_board_that_is_not_there(api: FakeAtsApi) -> None:
    dig = _digitizer(api, board_id=2)
    with pytest.raises(DeviceFault, match="no board 2 in system 1"):
        dig.start()
    dig.stop()
    assert api.called("AlazarAbortAsyncRead") == []  # nothing was armed


@pytest.mark.parametrize(
    "name",
    [
        "AlazarGetChannelInfo", "AlazarSetCaptureClock", "AlazarInputControlEx",
        "AlazarSetTriggerOperation", "AlazarSetExternalTrigger", "AlazarSetTriggerDelay",
        "AlazarSetTriggerTimeOut", "AlazarSetRecordSize", "AlazarBeforeAsyncRead",
        "AlazarPostAsyncBuffer", "AlazarStartCapture",
    ],
)  # fmt: skip
def test_a_failing_call_is_a_fault_naming_it_and_the_sdk_text(api: FakeAtsApi, name: str) -> None:
    api.fail[name] = 574  # ApiInvalidData
    dig = _digitizer(api)
    with pytest.raises(DeviceFault) as err:
        dig.start()
    assert str(err.value) == f"alazar: {name} failed: ApiInvalidData (574)"
    armed = name in ("AlazarPostAsyncBuffer", "AlazarStartCapture")
    assert len(api.called("AlazarAbortAsyncRead")) == (1 if armed else 0)
    assert not api.acquiring
    dig.stop()  # again: nothing more to do
    del api.fail[name]
    dig.start()  # the board works again
    assert dig.read(0.5).seq == 0
    dig.stop()


def test_failures_while_reading_stop_the_acquisition(api: FakeAtsApi) -> None:
    dig = _digitizer(api)
    dig.start()
    dig.read(0.5)
    api.fail["AlazarPostAsyncBuffer"] = 583  # not in the fake's texts: the code is shown
    with pytest.raises(DeviceFault, match=r"AlazarPostAsyncBuffer failed: return code 583"):
        dig.read(0.5)
    assert not api.acquiring
    del api.fail["AlazarPostAsyncBuffer"]
    dig.start()
    api.fail["AlazarWaitAsyncBufferComplete"] = 513
    with pytest.raises(DeviceFault, match=r"AlazarWaitAsyncBufferComplete failed: ApiFailed"):
        dig.read(0.5)
    assert not api.acquiring
    dig.stop()


def test_stop_is_idempotent_and_survives_a_failing_abort(
    api: FakeAtsApi, caplog: pytest.LogCaptureFixture
) -> None:
    dig = _digitizer(api)
    dig.stop()  # before any start
    dig.start()
    api.fail["AlazarAbortAsyncRead"] = 513
    with caplog.at_level(logging.ERROR, logger="octbot.hw.alazar"):
        dig.stop()  # logs, does not raise, keeps the buffers (the board may still write them)
        dig.stop()
    assert "AlazarAbortAsyncRead failed: ApiFailed" in caplog.text
    assert len(api.called("AlazarAbortAsyncRead")) == 1


def test_record_lengths_and_ranges_the_board_cannot_take(api: FakeAtsApi) -> None:
    with pytest.raises(DeviceFault, match="records a multiple of 128 samples, at least 256"):
        _digitizer(api, samples_per_record=2752).start()
    with pytest.raises(DeviceFault, match="input_range_mv = 300 is no ATS-SDK input range"):
        _digitizer(api, input_range_mv=300)
    # an SDK range the ATS9360 does not have: the board's own refusal
    with pytest.raises(DeviceFault, match="InputControlEx failed: ApiInvalidInputRange"):
        _digitizer(api, input_range_mv=800).start()
    assert not api.acquiring


@pytest.mark.parametrize("bits", [12, 14, 16])
def test_samples_come_down_from_the_upper_bits(bits: int) -> None:
    scale = 1 << (bits - 12)  # codes over the whole range of each width

    def codes(first: int, count: int, samples: int) -> np.ndarray:
        return ramp(first, count, samples) * np.uint16(scale)

    api = FakeAtsApi(bits=bits, spectrum=codes)
    with _digitizer(api) as dig:
        assert (dig.read(0.5).data == codes(0, 64, 256)).all()
    assert api.errors == [] and api.undeclared() == []


def test_ignore_bad_clock_passes_its_durations(api: FakeAtsApi) -> None:
    dig = _digitizer(api, ignore_bad_clock_good_s=4e-6, ignore_bad_clock_bad_s=5e-6)
    dig.start()
    ((h, enable, good, bad, _, _),) = api.called("AlazarOCTIgnoreBadClock")
    assert (h, enable, good, bad) == (HANDLE, 1, 4e-6, 5e-6)  # doubles, marshalled as doubles
    assert dig.trigger_cycle_s == pytest.approx(1e-5)  # what the board measured
    dig.stop()


def test_check_reads_the_ring_round_and_describes_the_board(api: FakeAtsApi) -> None:
    lines = asyncio.run(check(BACKEND, api.clock, library=api))
    assert len(lines) == 1
    line = lines[0]
    assert line.startswith("digitizer ATS9360 (system 1, board 1): 12-bit, channel A ±400 mV")
    assert "6 buffers of 64 × 256 samples (384 records)" in line
    assert "trigger rate ≈100.0 kHz" in line and "0 lost" in line
    assert not api.acquiring
    api.set_sweeping(False)
    with pytest.raises(DeviceFault, match="no sweep trigger"):
        asyncio.run(check(BACKEND, api.clock, library=api))
    assert not api.acquiring  # stopped after the fault


def test_the_rig_section_loads_and_is_checked() -> None:
    section = tomllib.loads(RIG_TOML)
    cfg = config.load(overrides=section)
    dig = cfg.rig.digitizer
    assert isinstance(dig, AlazarBackend)
    assert dig.samples_per_record % 128 == 0 and dig.records_per_buffer == 640
    bad = {"rig": {"digitizer": {**section["rig"]["digitizer"], "ignore_bad_clock_bad_s": 5e-6}}}
    with pytest.raises(config.ConfigError, match="both or neither"):
        config.load(overrides=bad)
    ok = {"rig": {"digitizer": {**section["rig"]["digitizer"], "ignore_bad_clock_bad_s": 5e-6,
                                "ignore_bad_clock_good_s": 6e-6}}}  # fmt: skip
    with pytest.raises(config.ConfigError, match="shorter than the sweep period"):
        config.load(overrides=ok)
