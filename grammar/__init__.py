"""The dmdl grammar, shipped as package data (``dmdl.grammar``); see ``dmdl.lark``."""
