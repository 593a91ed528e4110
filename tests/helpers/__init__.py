"""Shared test helpers: the problem factory (problems), and the factories of the adjoint, fcl,
QP and baseline tests. Session fixtures built from them are in tests/conftest.py."""
