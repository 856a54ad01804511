"""Exporters: npz, OBJ/PLY sequences, PC2, MDD, glTF/GLB, USD, MP4 video."""
