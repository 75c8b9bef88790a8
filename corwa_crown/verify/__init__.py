"""corwa_crown.verify"""
