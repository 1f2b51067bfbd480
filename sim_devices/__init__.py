"""Doubles implementing the device interface, and simulated robots."""
