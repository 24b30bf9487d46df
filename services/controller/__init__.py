"""Controller service logic (Sections III-VI of Herisse et al.): hover eq 8, landing eq 25,
gain condition eq 26, position estimate eqs 34-35, phases. No messaging here; see controller.py."""
