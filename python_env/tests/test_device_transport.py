"""The device transport's worker side: argument and frame checks here; the CUDA mapping and the
MJX step on it need an NVIDIA GPU (test_mjx.py, TRIAGE_MJX_TESTS=1)."""

import ctypes
import io
import os
import struct
import subprocess
import sys

import pytest

from triage_worker import cuda_interop, protocol


def test_buffer_specs_parse_and_bad_ones_are_refused():
    assert cuda_interop.parse_buffers("5:1024,7:256") == ((5, 1024), (7, 256))
    for bad in ["", "5:1024", "5:1024,7", "a:1,2:3", "5:0,7:256", "-1:4,2:4", "1:2,3:4,5:6"]:
        with pytest.raises(ValueError, match="FD:BYTES,FD:BYTES"):
            cuda_interop.parse_buffers(bad)


def test_step_dev_frames():
    buf = io.BytesIO()
    protocol.write_frame(buf, protocol.STEP_DEV, struct.pack("<I", 4096))
    buf.seek(0)
    kind, payload = protocol.read_frame(buf)
    assert kind == protocol.STEP_DEV and protocol.parse_step_dev(payload) == 4096
    with pytest.raises(protocol.ProtocolError, match="not 4"):
        protocol.parse_step_dev(b"\x00" * 5)


def _has_cuda():
    try:
        ctypes.CDLL("libcuda.so.1")
        return True
    except OSError:
        return False


@pytest.mark.skipif(_has_cuda(), reason="a CUDA driver is installed here")
def test_no_cuda_driver_is_a_clear_error():
    with pytest.raises(cuda_interop.CudaError, match="--transport shm"):
        cuda_interop.Driver()


def test_the_worker_refuses_the_device_transport_on_mujoco():
    # the first frame is the ERROR saying why; nothing is stepped
    p = subprocess.run(
        [sys.executable, "-m", "triage_worker", "--backend", "mujoco", "--device-buffers", "3:4096,4:4096", "--device-capacity", "8"],
        input=b"", capture_output=True, timeout=120, cwd=os.path.dirname(os.path.dirname(os.path.abspath(cuda_interop.__file__))),
    )
    frame = protocol.read_frame(io.BytesIO(p.stdout))
    assert frame is not None, p.stderr[-1000:]
    kind, payload = frame
    assert kind == protocol.ERROR, (kind, payload, p.stderr[-500:])
    assert b"needs an mjx backend" in payload
    assert p.returncode == 2
