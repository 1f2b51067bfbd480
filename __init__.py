"""hapbridge: a hardware-in-the-loop haptic teleoperation bridge.

Subpackages (the folders are the architecture):

- :mod:`hapbridge.drivers` -- the one device interface, its error tree and
  registry, and the real device drivers;
- :mod:`hapbridge.sim_devices` -- doubles that implement the same interface;
- :mod:`hapbridge.control` -- pure control math (TDPC, ARC, cooperative laws);
- :mod:`hapbridge.bridge` -- everything that runs a site (loop, links, CLI).
"""

__version__ = "0.1.0"
"""The one version number: pyproject.toml reads it from here (``[tool.setuptools.dynamic]``)."""
