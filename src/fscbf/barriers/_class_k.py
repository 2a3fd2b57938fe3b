"""Extended class-K functions `alpha: R -> R` (strictly increasing, `alpha(0) = 0`)."""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax import Array

__all__ = ["AbstractClassK", "ClassK", "Linear", "as_class_k"]


class AbstractClassK(eqx.Module):
    """An extended class-K function `alpha: R -> R` (strictly increasing, `alpha(0) = 0`)."""

    @abc.abstractmethod
    def __call__(self, h: Array) -> Array: ...


class Linear(AbstractClassK):
    r"""$\alpha(h) = \text{gain} \cdot h$, `gain > 0`."""

    gain: float | Array

    def __check_init__(self) -> None:
        if not isinstance(self.gain, jax.core.Tracer) and not np.all(np.asarray(self.gain) > 0):
            raise ValueError(f"class-K `gain` must be > 0; got {self.gain}.")

    def __call__(self, h: Array) -> Array:
        return self.gain * h


class ClassK(AbstractClassK):
    """A user-given extended class-K function, e.g. `ClassK(lambda h: h ** 3)`."""

    fn: Callable[[Array], Array] = eqx.field(static=True)

    def __call__(self, h: Array) -> Array:
        return self.fn(h)


def as_class_k(alpha: Any, k: int) -> AbstractClassK:
    """`alphas[k]` as a class-K function: a number is a linear gain, a callable is used as
    is; anything else raises a `TypeError` naming `alphas[k]`."""
    if isinstance(alpha, AbstractClassK):
        return alpha
    if callable(alpha):
        return ClassK(alpha)
    try:
        gain = float(alpha)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"`alphas[{k}]` must be a positive number (linear gain), a callable or an "
            f"AbstractClassK; got {alpha!r}."
        ) from e
    return Linear(gain)
