"""Shared core of the RGB-D driving toolchain.

`edge.models` (torch) holds the model zoo; everything else directly in `edge` stays torch-free
so that the car can import it.
"""

__version__ = "0.2.0"
