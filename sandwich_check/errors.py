"""The checker's two ways to say no."""


class Failed(Exception):
    """A check that fails: the message names the cell, the box of P or the input, and the check."""


class CannotCheck(Exception):
    """The claim is outside what this checker has equations for: never "holds"."""
