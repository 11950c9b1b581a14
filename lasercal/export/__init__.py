"""export layer of lasercal."""
