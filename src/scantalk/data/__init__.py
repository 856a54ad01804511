"""Data: audio decoding, dataset adapters (VOCAset, BIWI_6, Multiface, generic), split protocols, procedural data."""
