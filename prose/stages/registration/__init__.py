"""stages/registration"""
