"""Novint Falcon driver: wire protocol, Stamper kinematics, transports (pyusb, pyserial), device.

Import the device as ``hapbridge.drivers.falcon.device.FalconDevice`` (registry
name ``"novint-falcon"``); nothing is imported here so the pure modules load
without pyusb or pyserial.
"""
