"""A C double of the OpenHaptics libHD subset the Omni driver calls.

:func:`build.build` compiles ``libhd_stub.c`` into a shared library; the driver
loads it with ``library_path`` like the vendor's ``libHD.so``.
"""
