"""model layer of lasercal."""
