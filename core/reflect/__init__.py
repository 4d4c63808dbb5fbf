"""The seed's reflection math, shared by every stage and by the fixtures.

sh (real spherical harmonics, projection, fitting, rotation), latlong (lat-long
maps), irradiance (the clamped-cosine filter), microfacet (BRDF models) and brute
(the brute-force reference integrator). See docs/DESIGN.md, "reflect API".
"""
