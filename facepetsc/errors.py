"""Project errors: the CLI prints them as one clear line and exits non-zero."""


class FacepetscError(Exception):
    """Base of every error facepetsc reports to its user."""


class InputError(FacepetscError, ValueError):
    """Bad input: a file, an option or a parameter that cannot be used."""


class NumericalError(FacepetscError, ArithmeticError):
    """Numerical trouble: singular system, KSP divergence, NaN/Inf."""
