# The TeamHOI paper's reported figures (CVPR 2026), as transcribed in the project's method
# description, section 12 "Reported results" (spec 12; docs/method.md). Units: SR and
# t_coop in %, d in m, |J| in m/s^3. Each figure is one value per team size and condition: the
# paper does not break its figures down by table shape (its evaluation mixes square, rectangle
# and round tables), so `teamhoi eval --tables paper` compares them with the row pooled over
# the three shapes. A figure the paper does not report is simply absent (never guessed).
#
# condition: normal (spec 2 default tables), heavy (5x top mass), small / large (zero-shot
# sizes, spec 2). paper_table: the table of the paper the figure is from.
source: "TeamHOI (CVPR 2026), Tables 1, 3 and 4, as listed in docs/method.md, section 12 (Reported results)"
figures:
  # Table 1: TeamHOI vs CooHOI*, normal weight: SR / d, t_coop, |J|
  - {paper_table: 1, method: TeamHOI, condition: normal, team_size: 2, success_rate: 99.1, distance: 0.06, coop_ratio: 95.2, mean_abs_jerk: 51.0}
  - {paper_table: 1, method: TeamHOI, condition: normal, team_size: 4, success_rate: 99.2, distance: 0.08, coop_ratio: 96.1, mean_abs_jerk: 44.7}
  - {paper_table: 1, method: TeamHOI, condition: normal, team_size: 8, success_rate: 97.5, distance: 0.18, coop_ratio: 90.1, mean_abs_jerk: 34.2}
  # Table 1, heavy 5x tables (SR / d)
  - {paper_table: 1, method: TeamHOI, condition: heavy, team_size: 4, success_rate: 3.5, distance: 4.78}
  - {paper_table: 1, method: TeamHOI, condition: heavy, team_size: 8, success_rate: 81.1, distance: 0.49}
  # Table 1, CooHOI* baselines (one model per team size; SR / d)
  - {paper_table: 1, method: CooHOI*-2, condition: normal, team_size: 2, success_rate: 97.5, distance: 0.19}
  - {paper_table: 1, method: CooHOI*-2, condition: normal, team_size: 4, success_rate: 73.2, distance: 1.49}
  - {paper_table: 1, method: CooHOI*-2, condition: normal, team_size: 8, success_rate: 10.1, distance: 4.25}
  - {paper_table: 1, method: CooHOI*-4, condition: normal, team_size: 2, success_rate: 95.5, distance: 0.18}
  - {paper_table: 1, method: CooHOI*-4, condition: normal, team_size: 4, success_rate: 94.5, distance: 0.36}
  - {paper_table: 1, method: CooHOI*-4, condition: normal, team_size: 8, success_rate: 61.5, distance: 1.83}
  - {paper_table: 1, method: CooHOI*-8, condition: normal, team_size: 2, success_rate: 29.4, distance: 3.60}
  - {paper_table: 1, method: CooHOI*-8, condition: normal, team_size: 4, success_rate: 52.4, distance: 2.68}
  - {paper_table: 1, method: CooHOI*-8, condition: normal, team_size: 8, success_rate: 42.2, distance: 3.83}
  # Table 3: SR of every team size, normal weight
  - {paper_table: 3, method: TeamHOI, condition: normal, team_size: 2, success_rate: 99.1}
  - {paper_table: 3, method: TeamHOI, condition: normal, team_size: 3, success_rate: 99.4}
  - {paper_table: 3, method: TeamHOI, condition: normal, team_size: 4, success_rate: 99.2}
  - {paper_table: 3, method: TeamHOI, condition: normal, team_size: 5, success_rate: 99.5}
  - {paper_table: 3, method: TeamHOI, condition: normal, team_size: 6, success_rate: 99.3}
  - {paper_table: 3, method: TeamHOI, condition: normal, team_size: 7, success_rate: 98.6}
  - {paper_table: 3, method: TeamHOI, condition: normal, team_size: 8, success_rate: 97.5}
  # Table 3, heavy 5x tables (the paper reports 4..8)
  - {paper_table: 3, method: TeamHOI, condition: heavy, team_size: 4, success_rate: 3.5}
  - {paper_table: 3, method: TeamHOI, condition: heavy, team_size: 5, success_rate: 18.2}
  - {paper_table: 3, method: TeamHOI, condition: heavy, team_size: 6, success_rate: 50.1}
  - {paper_table: 3, method: TeamHOI, condition: heavy, team_size: 7, success_rate: 71.6}
  - {paper_table: 3, method: TeamHOI, condition: heavy, team_size: 8, success_rate: 81.1}
  # Table 4: zero-shot table sizes (trained on 2..8 agents and the normal tables)
  - {paper_table: 4, method: TeamHOI, condition: small, team_size: 2, success_rate: 93.1}
  - {paper_table: 4, method: TeamHOI, condition: small, team_size: 3, success_rate: 97.5}
  - {paper_table: 4, method: TeamHOI, condition: small, team_size: 4, success_rate: 98.4}
  - {paper_table: 4, method: TeamHOI, condition: small, team_size: 8, success_rate: 96.4}
  - {paper_table: 4, method: TeamHOI, condition: large, team_size: 2, success_rate: 71.0}
  - {paper_table: 4, method: TeamHOI, condition: large, team_size: 3, success_rate: 82.7}
  - {paper_table: 4, method: TeamHOI, condition: large, team_size: 4, success_rate: 85.3}
  - {paper_table: 4, method: TeamHOI, condition: large, team_size: 8, success_rate: 84.2}
  - {paper_table: 4, method: TeamHOI, condition: large, team_size: 12, success_rate: 80.6}
  - {paper_table: 4, method: TeamHOI, condition: large, team_size: 16, success_rate: 74.5, coop_ratio: 15.1}
