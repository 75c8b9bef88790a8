"""corwa_crown.reuse"""
