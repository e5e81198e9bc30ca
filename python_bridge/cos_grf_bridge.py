"""The Python side of cos-grf: the gfootball engine and nothing else.

The Rust binary embeds this file (src/python) and calls into it; everything it hands back is
plain data. Keep it thin: no learning, no bookkeeping.
"""

import importlib.metadata
import sys


def describe():
    """Facts about the embedded interpreter and the engine, for `cos-grf doctor`."""
    facts = {
        "executable": sys.executable,
        "version": sys.version.split()[0],
        "prefix": sys.prefix,
    }
    for package in ("numpy", "gym", "gfootball"):
        try:
            facts[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            facts[package] = "missing"
    try:
        import gfootball.env  # noqa: F401  (imports the compiled engine)

        facts["engine"] = "ok"
    except Exception as exc:  # reported, not raised: doctor prints it with the fix
        facts["engine"] = f"{type(exc).__name__}: {exc}"
    return facts
