"""corwa_crown.nets"""
