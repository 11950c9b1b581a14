"""solve layer of lasercal."""
