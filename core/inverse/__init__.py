"""The estimate stage's science: the forward model on samples and the inverse fits (material, lighting, both)."""
