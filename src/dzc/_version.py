"""The package version, in one place: ``pyproject.toml`` reads it from here (setuptools' dynamic
version), so ``import dzc`` does not need ``importlib.metadata`` (about 0.1 s at start-up)."""
__version__ = "0.1.0"
