"""Settings objects replace keyword lists: an old keyword names its new home.

`moved_to` wraps an entry point whose settings now live in one configured object (as
`optx.LevenbergMarquardt(rtol, atol)` holds a solver's), so that a call written for the old
keyword list fails with the line to write instead.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)


def moved_to(
    settings: type, keyword: str, renamed: dict[str, str] | None = None
) -> Callable[[F], F]:
    """Decorate a function whose former keyword arguments are now fields of `settings`, passed
    as `keyword=settings(...)`; `renamed` maps a former keyword to its field's new name. A call
    with a former keyword raises a `TypeError` naming where it went; the function's own
    signature is unchanged."""
    renamed = dict(renamed or {})
    fields = {f.name: f.name for f in dataclasses.fields(settings)} | renamed

    def wrap(fn: F) -> F:
        @functools.wraps(fn)
        def call(*args, **kwargs):
            moved = sorted(k for k in kwargs if k in fields and k != keyword)
            if moved:
                names = ", ".join(f"`{k}`" for k in moved)
                example = ", ".join(f"{fields[k]}=..." for k in moved)
                verb = "is" if len(moved) == 1 else "are"
                raise TypeError(
                    f"{fn.__name__}(): {names} {verb} now a setting of `{keyword}`: write "
                    f"{fn.__name__}(..., {keyword}={settings.__name__}({example}))."
                )
            return fn(*args, **kwargs)

        return call  # type: ignore[return-value]

    return wrap
