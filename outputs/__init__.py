"""facepetsc.outputs: result files made visible and usable (render, export, inspect)."""
