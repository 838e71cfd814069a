"""Compiled on first use: public entry points that run a cached jitted program when called eagerly.

A JAX function called outside `jax.jit` runs op by op — for a filter step or a verification call
that is hundreds to thousands of times slower than the compiled program. `compiled_method` makes a
method compile on its first eager call and reuse the program for the same object; `compiled_function`
does the same for a function of an object (a network) and arrays, per value of its static keywords
(a method name, a budget). The object is closed over, so a call flattens only the arrays; `jax.jit`'s
own cache handles new shapes. Inside a trace (`jit`, `vmap`, `grad`), or for an object whose leaves
are tracers, the plain code runs, so composed programs stay one program.
"""

from __future__ import annotations

import functools
import weakref

import jax

_PROGRAMS: dict[int, dict] = {}  # id(object) -> {key: jitted program}; emptied when the object dies


def tracing(*args) -> bool:
    """Returns whether any array leaf of `args` is a tracer (the call is inside a JAX transformation)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(args))


def _programs_of(owner) -> dict | None:
    """Returns the program cache of `owner`, made on first use; None where its leaves are tracers."""
    programs = _PROGRAMS.get(id(owner))
    if programs is None:
        if tracing(owner):
            return None
        programs = _PROGRAMS[id(owner)] = {}
        weakref.finalize(owner, _PROGRAMS.pop, id(owner), None)
    return programs


def compiled_method(method):
    """Returns `method` that, called eagerly, runs `jax.jit(method bound to the object)` compiled once per object."""

    @functools.wraps(method)
    def wrapper(self, *args):
        programs = None if tracing(*args) else _programs_of(self)
        if programs is None:
            return method(self, *args)
        if method.__qualname__ not in programs:  # a subclass's override and its super() call stay apart
            programs[method.__qualname__] = jax.jit(functools.partial(method, self))
        return programs[method.__qualname__](*args)

    return wrapper


def compiled_function(function):
    """Returns `function(owner, *arrays, **keywords)` that, called eagerly, runs a jitted program per owner and
    value of the keywords (all static: hashable), compiled on first use; inside a trace the plain function."""

    @functools.wraps(function)
    def wrapper(owner, *args, **keywords):
        programs = None if tracing(*args) else _programs_of(owner)
        try:
            key = (function.__qualname__, tuple(sorted(keywords.items())))
            hash(key)
        except TypeError:  # an unhashable keyword (an array budget): run as called
            programs = None
        if programs is None:
            return function(owner, *args, **keywords)
        if key not in programs:
            programs[key] = jax.jit(functools.partial(function, owner, **keywords))
        return programs[key](*args)

    return wrapper
