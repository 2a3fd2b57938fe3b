"""Extended class-K functions `alpha: R -> R` (strictly increasing, `alpha(0) = 0`)."""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._leaves import leaf_field

__all__ = ["AbstractClassK", "ClassK", "Linear", "as_class_k"]


class AbstractClassK(eqx.Module):
    """An extended class-K function `alpha: R -> R` (strictly increasing, `alpha(0) = 0`)."""

    @abc.abstractmethod
    def __call__(self, h: Array) -> Array: ...


class Linear(AbstractClassK):
    r"""$\alpha(h) = \text{gain} \cdot h$, `gain > 0` (a Python number is stored as a
    weakly typed 0-d array: a pytree leaf, so a new gain is not a new compiled program)."""

    gain: float | Array = leaf_field()

    def __check_init__(self) -> None:
        if not isinstance(self.gain, jax.core.Tracer) and not np.all(np.asarray(self.gain) > 0):
            raise ValueError(f"class-K `gain` must be > 0; got {self.gain}.")

    def __call__(self, h: Array) -> Array:
        # in `h`'s dtype: a float64 array gain must not promote a float32 rollout
        return jnp.asarray(self.gain, dtype=jnp.result_type(h)) * h


class ClassK(AbstractClassK):
    """A user-given extended class-K function, e.g. `ClassK(lambda h: h ** 3)`."""

    fn: Callable[[Array], Array] = eqx.field(static=True)

    def __call__(self, h: Array) -> Array:
        return self.fn(h)


def as_class_k(alpha: Any, k: int) -> AbstractClassK:
    """`alphas[k]` as a class-K function: a number or a scalar array (a traced one too, so
    gains can be differentiated and vmapped) is a linear gain, a callable is used as is;
    anything else raises a `TypeError` naming `alphas[k]`. A Python or numpy number becomes a
    weakly typed 0-d array (it takes the dtype of the rows it enters) and a JAX array stays
    itself: either way the gain is a pytree leaf, one compile for every value."""
    if isinstance(alpha, AbstractClassK):
        return alpha
    if isinstance(alpha, jax.Array | np.ndarray | np.generic):
        if jnp.ndim(alpha) != 0 or not jnp.issubdtype(jnp.result_type(alpha), jnp.number):
            raise TypeError(
                f"`alphas[{k}]` as an array must be a real scalar (a linear gain); got "
                f"shape {jnp.shape(alpha)}, dtype {jnp.result_type(alpha)}."
            )
        if isinstance(alpha, np.ndarray | np.generic):
            return Linear(float(alpha))
        if not jnp.issubdtype(alpha.dtype, jnp.floating):
            alpha = alpha.astype(jnp.result_type(float))
        return Linear(alpha)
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
