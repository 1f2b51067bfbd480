"""Device interface, error tree, registry and real device drivers."""
