"""The stages of PiH, one file each: encoders, lateral, longitudinal, decoder, selector."""
