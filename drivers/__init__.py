"""Depth sources behind one interface (see :mod:`drivers.base`)."""
