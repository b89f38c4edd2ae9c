"""Pictures of results: matplotlib figures and animations, pyvista renders in 3D."""
