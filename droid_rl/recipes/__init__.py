"""The training recipes: one experiment per domain, from generated demonstrations to a report.

Each recipe is a module with ``parse_args(argv)``, ``run(args)`` and ``main(argv)`` (the two in
order). ``droid-rl train NAME ARGS`` runs ``main(ARGS)`` of :data:`RECIPES` ``[NAME]``, and the
scripts ``recipes/NAME.py`` of the repository run the same code, so an installed package (a wheel)
trains as the checkout does.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence

from droid_rl.errors import ConfigError

__all__ = ["RECIPES", "get_recipe", "run_recipe"]

#: recipe name -> the module that holds it (imported on use: each loads its domain's stack)
RECIPES: dict[str, str] = {
    "cartpole": "droid_rl.recipes.cartpole",
    "mars": "droid_rl.recipes.mars",
}


def get_recipe(name: str) -> Callable[..., dict]:
    """The ``main(argv, prog=None) -> results`` of recipe ``name``.

    Raises:
        ConfigError: ``name`` is not a key of :data:`RECIPES`.
    """
    if name not in RECIPES:
        raise ConfigError(f"recipe {name!r} not found: expected one of {', '.join(sorted(RECIPES))}")
    return importlib.import_module(RECIPES[name]).main


def run_recipe(name: str, argv: Sequence[str]) -> dict:
    """Run recipe ``name`` with the flags ``argv`` (as ``droid-rl train NAME ARGV`` does)."""
    return get_recipe(name)(list(argv), prog=f"droid-rl train {name}")
