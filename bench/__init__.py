"""facepetsc.bench: the benchmarks, one home (`facepetsc bench plate|system|preprocess|surgery`)."""
