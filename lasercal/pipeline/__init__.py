"""pipeline layer of lasercal."""
