"""corwa_crown.systems"""
