"""image layer of lasercal."""
