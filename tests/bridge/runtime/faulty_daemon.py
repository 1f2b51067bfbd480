"""``hapbridge`` with a test switch in every device: a real daemon process whose
device reads hang (or raise) once a flag file exists.

    HB_FAULT_FLAG=/tmp/x HB_FAULT=hang python faulty_daemon.py run --config SITE.toml ...

``HB_FAULT=hang``: the next read sleeps for an hour (a driver call that never
returns; it releases the GIL, so every other thread goes on). ``HB_FAULT=crash``:
the next read raises a ``RuntimeError`` (a driver bug in the middle of a run).
Used by the watchdog and exit-code tests; never by the product.
"""

from __future__ import annotations

import os
import sys
import time

from hapbridge.drivers import registry

_real_create = registry.create


def _create(type_name, options, **kw):
    dev = _real_create(type_name, options, **kw)
    flag, fault = os.environ["HB_FAULT_FLAG"], os.environ.get("HB_FAULT", "hang")
    read = dev.read

    def faulty_read(*args, **kwargs):
        if os.path.exists(flag):
            if fault == "crash":
                raise RuntimeError("injected driver bug")
            time.sleep(3600)
        return read(*args, **kwargs)

    dev.read = faulty_read
    return dev


registry.create = _create

if __name__ == "__main__":
    from hapbridge.cli import main

    sys.exit(main(sys.argv[1:]))
