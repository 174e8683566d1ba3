"""The integrators of Eq. (7): the classical RK4 solver class, the naive fixed-step method, the
accurate stick-slip method and the semi-implicit imex method."""

from . import imex as imex, naive as naive, rk4 as rk4, stickslip as stickslip
