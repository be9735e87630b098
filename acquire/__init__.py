"""acquire: wire format, decoder, serial reader, ring buffer, session log, importers, simulator.

Depends on nothing else in gyromag (acquire <- calib <- fusion <- viz).
"""
