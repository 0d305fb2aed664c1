"""Where funnel libraries are cached, and under which key.

A library is stored in ``<cache root>/<name>-<method>-<key>/``; the root is ``cache_dir``, else
``$DRAKE_FUNNELS_CACHE``, else ``~/.cache/drake_funnels``. The key hashes the settings the
caller names (robot parameters, the disturbance box, the funnel configuration, the first inlet
guess) and the code the funnels are computed by: the syntax trees, without docstrings, of
``systems/``, ``primitives/``, ``funnels/`` (less the verifier, which checks funnels and makes
none) and the robot's module. Editing documentation keeps a cached library; editing code or
settings recomputes it.
"""

from __future__ import annotations

import ast
import hashlib
import os
from pathlib import Path

import drake_funnels

#: Environment variable naming the cache root.
CACHE_ENV = "DRAKE_FUNNELS_CACHE"

#: Default cache root.
DEFAULT_CACHE_ROOT = "~/.cache/drake_funnels"

#: The package folders whose code makes funnels (relative to the package root).
FUNNEL_CODE = ("systems", "primitives", "funnels")

#: Modules and folders (ending in "/") under FUNNEL_CODE that make no funnel (not hashed).
NOT_FUNNEL_CODE = ("funnels/verify/", "funnels/cache.py")


def cache_root(cache_dir: str | Path | None = None) -> Path:
    """The cache root: ``cache_dir``, else ``$DRAKE_FUNNELS_CACHE``, else the default."""
    return Path(cache_dir or os.environ.get(CACHE_ENV, DEFAULT_CACHE_ROOT)).expanduser()


def code_fingerprint(source: str) -> str:
    """The source's syntax tree without docstrings (comments are not in it)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def cache_key(settings, robot_module: str) -> str:
    """16 hex digits of sha256 over ``repr(settings)`` and the funnel code plus
    ``robot_module`` (a path relative to the package root, e.g. ``"robots/car.py"``)."""
    digest = hashlib.sha256(repr(settings).encode())
    root = Path(drake_funnels.__file__).parent
    files = [root / robot_module]
    for folder in FUNNEL_CODE:
        files += sorted((root / folder).rglob("*.py"))
    for file in files:
        if _not_funnel_code(file.relative_to(root).as_posix()):
            continue
        digest.update(code_fingerprint(file.read_text()).encode())
    return digest.hexdigest()[:16]


def _not_funnel_code(path: str) -> bool:
    """Whether ``path`` (relative to the package root) is in NOT_FUNNEL_CODE or in one of its
    folders."""
    return any(
        path == entry or (entry.endswith("/") and path.startswith(entry))
        for entry in NOT_FUNNEL_CODE
    )


def library_cache_path(
    name: str, method: str, settings, robot_module: str, cache_dir=None
) -> Path | None:
    """Where a library of these settings is cached (None when ``cache_dir is False``)."""
    if cache_dir is False:
        return None
    return cache_root(cache_dir) / f"{name}-{method}-{cache_key(settings, robot_module)}"
