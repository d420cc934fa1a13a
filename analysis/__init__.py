"""Studies and analyses run from ``tools/``: not part of the installed runtime package."""
