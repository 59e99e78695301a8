"""The object side: the BEO shape subspace (VBPCA) and HBEONet, depth image -> BEO coefficients."""
