"""corwa_crown.certificate"""
