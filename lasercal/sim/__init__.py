"""sim layer of lasercal."""
