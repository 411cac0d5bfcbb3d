# SPEC §9 "paper": the reference experiment. Most values are the dataclass defaults; the paper's
# numbers that define the scenario are pinned here so that retuning a default cannot change it.
n_defenders: 3
duration_s: 180.0            # timeout
sensors:
  rate_hz: 10.0              # 10 Hz scans, 100 Hz prediction (the world step)
  noise_std: 0.02            # m per axis (the paper's "variance 0.02 m" is a standard deviation)
intruder:
  attack_start_s: 33.0       # after >= 30 s of Phase 1 (the Defenders reach it by 1.5 s)
defender:
  encirclement:              # paper gains
    r_min: 0.5
    k_phi: 2.1
    k_r: 15.0
    k_omega: 1.1
  mission:
    r_detec: 3.5             # yellow zone
    r_safe: 1.0              # red zone
