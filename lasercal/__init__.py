"""lasercal: calibrate a robot's thermal and visible cameras against a terrestrial laser scan.

Layers (each imports only from the ones above it): geometry -> model -> scan / image -> solve -> pipeline ->
export / report -> sim -> cli.
"""

__version__ = "0.1.0"
