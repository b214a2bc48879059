"""Command-line interface; see :mod:`torchgesture.cli.__main__`."""
