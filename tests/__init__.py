"""The test suite (a package, so that tests/helpers is importable as tests.helpers)."""
