"""facepetsc.preprocess: CT in, model.h5 out (ct_io, defaults, pipeline and its stages)."""
