"""Finding our own error inside whatever wrapped it on the way up (a Ray task error, a
Ray Data user-code error, RLlib's learner group, an ``except ... from``)."""

from __future__ import annotations

from collections.abc import Callable


def in_chain(
    e: BaseException | None, match: Callable[[BaseException], bool]
) -> BaseException | None:
    """The first exception in ``e``'s chain (itself, a Ray task error's ``cause``, then
    ``__cause__`` and ``__context__``) that ``match`` accepts."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if match(e):
            return e
        e = getattr(e, "cause", None) or e.__cause__ or e.__context__
    return None


def innermost(e: BaseException | None, kind: type[BaseException]) -> BaseException | None:
    """The deepest ``kind`` in ``e``'s chain: the one raised first, whose message is its
    own (Ray's wrappers subclass the error they carry and add a traceback to its text)."""
    found = None
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, kind):
            found = e
        e = getattr(e, "cause", None) or e.__cause__ or e.__context__
    return found
