"""corwa_crown.sim"""
