"""Pure control math: no I/O, no clocks; formulas take an explicit dt."""
