"""Tests of the ``experiments`` package (the reproduction's commands and modules); the library's
tests, one directory up, import nothing from ``experiments``."""
