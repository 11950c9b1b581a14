"""report layer of lasercal."""
