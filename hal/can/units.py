"""Joint ⇄ motor ⇄ drive-integer conversions, per joint, from the drive's config.

With gear ratio N, mounting direction s = ±1 and zero offset q₀ (the joint angle where the
motor reads zero), for an ideal gear:

    θ_m = s N (q − q₀)        ω_m = s N q̇        τ_m = s τ / N

CiA 402 integers: position actual 0x6064 = round(θ_m · counts_per_rad), velocity actual 0x606C
= round(ω_m · velocity_counts_per_rad_s), target torque 0x6071 = round(1000 τ_m / τ_rated)
(per mille of the motor rated torque 0x6076, CiA 402 §6.9), saturated to int16.
"""

from __future__ import annotations

from dataclasses import dataclass

from hal.can.config import DriveConfig

_I16 = (-32768, 32767)


@dataclass(frozen=True)
class JointUnits:
    gear_ratio: float = 1.0
    direction: int = 1
    zero_offset: float = 0.0
    counts_per_rad: float = 1.0
    velocity_counts_per_rad_s: float = 1.0
    rated_torque: float = 1.0

    @staticmethod
    def from_drive(d: DriveConfig) -> JointUnits:
        cpr = d.cpr() if (d.counts_per_rad or d.counts_per_rev) else 1.0
        return JointUnits(
            gear_ratio=d.gear_ratio,
            direction=int(d.direction),
            zero_offset=d.zero_offset,
            counts_per_rad=cpr,
            velocity_counts_per_rad_s=d.velocity_counts_per_rad_s or cpr,
            rated_torque=d.rated_torque or 1.0,
        )

    # --- joint <-> motor (SI) ---------------------------------------------------------------
    def motor_angle(self, q: float) -> float:
        return self.direction * self.gear_ratio * (q - self.zero_offset)

    def joint_angle(self, theta_m: float) -> float:
        return self.zero_offset + self.direction * theta_m / self.gear_ratio

    def motor_velocity(self, dq: float) -> float:
        return self.direction * self.gear_ratio * dq

    def joint_velocity(self, omega_m: float) -> float:
        return self.direction * omega_m / self.gear_ratio

    def motor_torque(self, tau: float) -> float:
        return self.direction * tau / self.gear_ratio

    def joint_torque(self, tau_m: float) -> float:
        return self.direction * self.gear_ratio * tau_m

    # --- CiA 402 integers -------------------------------------------------------------------
    def torque_to_permille(self, tau: float) -> int:
        """0x6071 for a joint torque τ [N·m]: round(1000 s τ / (N τ_rated)), int16-saturated.
        (``motor_torque`` written out: this runs per drive and cycle on the control thread.)"""
        v = round(1000.0 * (self.direction * tau / self.gear_ratio) / self.rated_torque)
        return -32768 if v < -32768 else (32767 if v > 32767 else v)

    def joint_values(self, position: int, velocity: int, torque: int) -> tuple[float, float, float]:
        """(q, q̇, τ) of one drive's 0x6064 / 0x606C / 0x6077: :meth:`counts_to_q`,
        :meth:`counts_to_dq` and :meth:`permille_to_torque` written out in one call (the same
        operations in the same order, so the same bits; the cyclic path calls it per drive)."""
        d, n = self.direction, self.gear_ratio
        return (self.zero_offset + d * (position / self.counts_per_rad) / n,
                d * (velocity / self.velocity_counts_per_rad_s) / n,
                d * n * (torque * self.rated_torque / 1000.0))

    def permille_to_torque(self, permille: int) -> float:
        """Joint torque of a 0x6071 / 0x6077 value."""
        return self.joint_torque(permille * self.rated_torque / 1000.0)

    def torque_step(self) -> float:
        """Joint torque of one per-mille step, N τ_rated / 1000."""
        return self.gear_ratio * self.rated_torque / 1000.0

    def q_to_counts(self, q: float) -> int:
        return round(self.motor_angle(q) * self.counts_per_rad)

    def counts_to_q(self, counts: int) -> float:
        return self.joint_angle(counts / self.counts_per_rad)

    def dq_to_counts(self, dq: float) -> int:
        return round(self.motor_velocity(dq) * self.velocity_counts_per_rad_s)

    def counts_to_dq(self, counts: int) -> float:
        return self.joint_velocity(counts / self.velocity_counts_per_rad_s)
