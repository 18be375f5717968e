"""Quick start: room -> what the drone's microphones hear -> localize -> attack -> defend."""

from pathlib import Path

import acoustics
import attacks

MODEL = Path(__file__).resolve().parents[1] / "assets" / "models" / "room_small.pt"

room = acoustics.load_room("room")  # a 5 m x 5 m room (assets/rooms/room.json)
localizer = attacks.load_localizer(MODEL, room="room")  # the shipped small localizer

# What the 8-mic ring hears hovering at (1.5, 3.0), yaw 0, under the learned modulation.
pose = (1.5, 3.0, 0.0)
mics = acoustics.listen(room, pose, localizer.modulation_schedule(), order=1)
print("heard", mics.shape, "Pa; localized at", localizer.locate(mics[None], [pose[2]])[0], "m")

# A universal attack on 16 test poses: a speaker near the floor plays one sound for all.
problem = attacks.AttackProblem.from_checkpoint(MODEL, max_samples=16)
result = problem.attack(attacks.PGDConfig(beta=1.0, gamma=2.0, iterations=10))
defended = problem.defend(result, method="fast")  # rotor phase shifts delineate the speaker

print(f"clean     scaled RMS {result.clean_rms:.4f}")
print(f"attacked  scaled RMS {result.attacked_rms:.4f}")
print(f"recovered scaled RMS {defended.recovered_rms:.4f}")
