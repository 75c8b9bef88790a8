"""corwa_crown.train"""
