"""The installed package's version, for `--version` (a module of its own: the console script
answers `wiremote --version` with it before the command line's modules are imported)."""


def version() -> str:
    """The installed package's version (pyproject.toml's, through the package metadata)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("wiremote")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"
