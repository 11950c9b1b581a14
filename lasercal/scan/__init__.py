"""scan layer of lasercal."""
