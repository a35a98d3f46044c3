"""stages/correspondence"""
