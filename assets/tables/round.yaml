# spec 2: round table, top density 600 kg/m^3
name: round
kind: round            # box | round
size: [2.0, 2.0]        # [width, depth] of the top (m); round: [2R, 2R]
thickness: 0.04         # top thickness (m); the body frame is the top's centre
top_mass: 75.4
leg_size: [0.04, 0.04]  # leg cross-section (m)
leg_length: 0.82        # legs hang from the top's bottom face: centre 0.84 m when standing
leg_inset: 0.12         # leg centre inset from the top's edge (round: along the diagonals)
leg_mass: 0.73          # kg per leg (4 legs)
