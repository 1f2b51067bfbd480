"""The ctypes binding against the compiled stub: types, signatures, errors."""

from __future__ import annotations

import ctypes
import os

import pytest

from hapbridge.drivers.omni import libhd as hd
from hapbridge.errors import DeviceBusyError, DeviceDisconnectedError, DeviceFaultError, DeviceNotFoundError


def test_types_have_the_vendor_sizes():
    assert ctypes.sizeof(hd.HHD) == ctypes.sizeof(ctypes.c_uint)
    assert ctypes.sizeof(hd.HDboolean) == 1
    assert ctypes.sizeof(hd.HDSchedulerHandle) == ctypes.sizeof(ctypes.c_ulong)
    assert [f[0] for f in hd.HDErrorInfo._fields_] == ["errorCode", "internalErrorCode", "hHD"]
    assert ctypes.sizeof(hd.HDErrorInfo) == 12
    assert hd.HD_CALLBACK_DONE == 0 and hd.HD_CALLBACK_CONTINUE == 1


@pytest.mark.parametrize("name,value", [
    ("HD_INVALID_HANDLE", 0xFFFFFFFF), ("HD_DEFAULT_SCHEDULER_PRIORITY", 32767),
    ("HD_CURRENT_BUTTONS", 0x2000), ("HD_CURRENT_POSITION", 0x2050), ("HD_CURRENT_VELOCITY", 0x2051),
    ("HD_CURRENT_GIMBAL_ANGLES", 0x2150), ("HD_DEVICE_MODEL_TYPE", 0x2501), ("HD_UPDATE_RATE", 0x2600),
    ("HD_NOMINAL_MAX_FORCE", 0x2603), ("HD_NOMINAL_MAX_DAMPING", 0x2609), ("HD_CURRENT_FORCE", 0x2700),
    ("HD_FORCE_OUTPUT", 0x4000), ("HD_EXCEEDED_MAX_FORCE", 0x0201), ("HD_DEVICE_FAULT", 0x0300),
    ("HD_DEVICE_ALREADY_INITIATED", 0x0301), ("HD_COMM_ERROR", 0x0302), ("HD_COMM_CONFIG_ERROR", 0x0303),
    ("HD_ILLEGAL_BEGIN", 0x0400), ("HD_SCHEDULER_FULL", 0x0501), ("HD_INVALID_LICENSE", 0x0600),
])
def test_constants_match_the_vendor_header(name, value):
    # Values of OpenHaptics' hdDefines.h v3.00.66; mock headers found online differ.
    assert getattr(hd, name) == value


def test_every_call_has_argtypes_and_restype(stub_path):
    lib = hd.LibHD(stub_path)
    for name, restype, argtypes in hd._SIGNATURES:
        fn = getattr(lib.lib, name)
        assert fn.argtypes == argtypes, name
        assert fn.restype is restype, name
    with pytest.raises(ctypes.ArgumentError):
        lib.hdSetDoublev(hd.HD_CURRENT_FORCE, "not a pointer")


def test_error_info_by_value_and_mapped_with_code_and_string(stub, stub_path):
    lib = hd.LibHD(stub_path)
    assert lib.hdGetError().errorCode == hd.HD_SUCCESS
    h = lib.hdInitDevice(None)
    assert h != hd.HD_INVALID_HANDLE
    lib.check("first init")  # no error pending
    assert lib.hdInitDevice(None) == hd.HD_INVALID_HANDLE
    with pytest.raises(DeviceBusyError) as info:
        lib.check("second init")
    assert info.value.code == hd.HD_DEVICE_ALREADY_INITIATED
    assert info.value.vendor_message == lib.error_string(hd.HD_DEVICE_ALREADY_INITIATED) != ""
    assert "0x0301" in str(info.value) and "HD_DEVICE_ALREADY_INITIATED" in str(info.value)
    assert lib.hdGetError().errorCode == hd.HD_SUCCESS  # check() drained the stack
    lib.hdDisableDevice(h)
    lib.check("disable")
    assert lib.hdInitDevice(b"no such configuration") == hd.HD_INVALID_HANDLE
    with pytest.raises(DeviceDisconnectedError) as info:
        lib.check("init by name")
    assert info.value.code == hd.HD_COMM_CONFIG_ERROR


def test_errors_outside_a_frame_are_reported(stub, stub_path):
    lib = hd.LibHD(stub_path)
    h = lib.hdInitDevice(None)
    force = (ctypes.c_double * 3)(0.1, 0.0, 0.0)
    lib.hdSetDoublev(hd.HD_CURRENT_FORCE, force)
    with pytest.raises(DeviceFaultError) as info:
        lib.check("set force outside a frame")
    assert info.value.code == hd.HD_FRAME_ERROR
    lib.hdEndFrame(h)
    with pytest.raises(DeviceFaultError) as info:
        lib.check("end without begin")
    assert info.value.code == hd.HD_ILLEGAL_END
    lib.hdGetDoublev(0x2052, (ctypes.c_double * 16)())  # HD_CURRENT_TRANSFORM: not modelled by the stub
    with pytest.raises(DeviceFaultError) as info:
        lib.check("transform")
    assert info.value.code == hd.HD_INVALID_ENUM
    lib.hdDisableDevice(h)


@pytest.mark.parametrize("code,cls", [
    (hd.HD_COMM_ERROR, DeviceDisconnectedError), (hd.HD_COMM_CONFIG_ERROR, DeviceDisconnectedError),
    (hd.HD_DEVICE_FAULT, DeviceFaultError), (hd.HD_EXCEEDED_MAX_FORCE, DeviceFaultError),
    (hd.HD_EXCEEDED_MAX_VELOCITY, DeviceFaultError), (hd.HD_DEVICE_ALREADY_INITIATED, DeviceBusyError),
    (hd.HD_INVALID_LICENSE, DeviceFaultError), (0x7777, DeviceFaultError),
])
def test_error_mapping_keeps_code_and_vendor_text(code, cls):
    exc = hd.error_from_code(code, "vendor words", "hdSomething", internal=7)
    assert isinstance(exc, cls)
    assert exc.code == code and exc.vendor_message == "vendor words"
    assert "hdSomething" in str(exc) and "vendor words" in str(exc) and "internal code 7" in str(exc)


def test_library_not_found_says_where_openhaptics_installs(tmp_path):
    with pytest.raises(DeviceNotFoundError) as info:
        hd.LibHD(tmp_path / "libHD.so")
    msg = str(info.value)
    assert "/usr/lib/libHD.so" in msg and "OpenHaptics" in msg and "library_path" in msg


def test_a_library_that_is_not_libhd_is_refused():
    libm = next((p for p in ("/lib/x86_64-linux-gnu/libm.so.6", "/usr/lib/x86_64-linux-gnu/libm.so.6",
                             "/lib64/libm.so.6") if os.path.isfile(p)), None)
    if libm is None:
        pytest.skip("no libm.so.6 at a known path to stand in for a wrong library")
    with pytest.raises(DeviceNotFoundError, match="not a usable libHD: it lacks hdInitDevice"):
        hd.LibHD(libm)


def test_synchronous_callback_runs_on_the_servo_thread_until_done(stub, stub_path):
    import threading

    lib = hd.LibHD(stub_path)
    h = lib.hdInitDevice(None)
    lib.hdStartScheduler()
    calls = []

    def cb(_data):
        calls.append(threading.get_ident())
        return hd.HD_CALLBACK_DONE if len(calls) == 3 else hd.HD_CALLBACK_CONTINUE

    fn = hd.HDSchedulerCallback(cb)
    try:
        lib.hdScheduleSynchronous(fn, None, hd.HD_DEFAULT_SCHEDULER_PRIORITY)
        lib.check("hdScheduleSynchronous")
    finally:
        lib.hdStopScheduler()
        lib.hdDisableDevice(h)
    assert len(calls) == 3  # returned only once the callback said DONE
    assert threading.get_ident() not in calls  # it ran on the servo thread
    assert stub.scheduled_count() == 0
