"""The appendix's DLA sub.vi code (thesis Appendix 1), transcribed with the OCR repairs of docs/thesis.md.

Repairs: ``AA`` → ``A4``; ``6*kd2/1*ct`` → ``6*kd2/l*ct``; ``mp*1``, ``g*1`` → ``mp*l``, ``g*l``; in u2
``(dx-dxd+lambda2*dx)xd))`` → ``(dx-dxd+lambda1*(x-xd))``; ``thetathetad`` → ``theta-thetad`` and
``dthetadthetad`` → ``dtheta-dthetad``; in dkd3 ``4*A1+4*A2-4*c)3*mp*ct*ct`` → ``4*A1+4*A2-3*mp*ct*ct``.
The LabVIEW formula node divides in floating point, so ``1/2`` is 0.5. ``alpha`` is the γ of (2.25).
"""

# ruff: noqa: E741
# fmt: off
from __future__ import annotations

import math


def appendix_dla(
    x: float, theta: float, dx: float, dtheta: float, xd: float, dxd: float, ddxd: float,
    thetad: float, dthetad: float, kd1: float, kd2: float, kd3: float,
    mp: float = 0.4802, l: float = 0.8509, g: float = 9.80093, A1: float = 10.1206, A2: float = 2.8188,
    A4: float = 4.9695, kd1f: float = 40.0, kd2f: float = -50.0, kd3f: float = 75.0, alpha: float = 0.5,
    lambda1: float = 0.85, lambda2: float = 1.7, beta: float = -100.0,
) -> dict[str, float]:
    """dkd1, dkd2, dkd3, u2 and ddthetad exactly as the appendix computes them."""
    sin, cos = math.sin, math.cos
    ct = cos(theta)
    dkd1 = beta * (kd1 - kd1f)
    dkd2 = 1/2*(4*kd1/(4*A1+4*A2-3*mp*ct*ct)*A4+6*kd2/l*ct/(4*A1+4*A2-3*mp*ct*ct)*A4)*mp*l*sin(theta)*dtheta/A4+(6*kd1/l*ct/(4*A1+4*A2-3*mp*ct*ct)+12*kd2*(A1+A2)/mp/(l*l)/(4*A1+4*A2-3*mp*ct*ct))*(1/3*mp*(l*l)*dtheta-1/12*mp*l*(2*kd2*l+3*kd3*ct)*(2*kd2*l+3*kd3*ct)/(2*kd1*l+3*kd2*ct)/(kd3*kd1-kd2*kd2)*beta*(kd1-kd1f)+1/6*(2*kd2*l+3*kd3*ct)*mp*l/(kd3*kd1-kd2*kd2)*beta*(kd2-kd2f)-1/12*(2*kd1*l+3*kd2*ct)*mp*l/(kd3*kd1-kd2*kd2)*beta*(kd3-kd3f))+beta*(kd2-kd2f)  # noqa: E501
    dkd3 = (4*kd2/(4*A1+4*A2-3*mp*ct*ct)*A4+6*kd3/l*ct/(4*A1+4*A2-3*mp*ct*ct)*A4)*mp*l*sin(theta)*dtheta/A4+2*(6*kd2/l*ct/(4*A1+4*A2-3*mp*ct*ct)+12*kd3*(A1+A2)/mp/(l*l)/(4*A1+4*A2-3*mp*ct*ct))*(1/3*mp*(l*l)*dtheta-1/12*mp*l*(2*kd2*l+3*kd3*ct)*(2*kd2*l+3*kd3*ct)/(2*kd1*l+3*kd2*ct)/(kd3*kd1-kd2*kd2)*beta*(kd1-kd1f)+1/6*(2*kd2*l+3*kd3*ct)*mp*l/(kd3*kd1-kd2*kd2)*beta*(kd2-kd2f)-1/12*(2*kd1*l+3*kd2*ct)*mp*l/(kd3*kd1-kd2*kd2)*beta*(kd3-kd3f))+beta*(kd3-kd3f)  # noqa: E501
    u2 = 1/2*mp*l*ct*(ddxd-lambda1*(dx-dxd))+1/2*mp*g*l*sin(theta)-1/2*alpha*mp*l*ct*(dx-dxd+lambda1*(x-xd))+1/3*alpha*mp*l*l*(dtheta-dthetad)+1/3*lambda2*mp*l*l*dtheta  # noqa: E501
    ddthetad = 3*(1/2*mp*l*ct*(ddxd-lambda1*(dx-dxd))-1/3*mp*l*l*dtheta*(dthetad-lambda2*(theta-thetad))+1/2*mp*g*l*sin(theta)-u2-1/2*alpha*mp*l*ct*(dx-dxd+lambda1*(x-xd))+1/3*alpha*mp*l*l*(dtheta-dthetad+lambda2*(theta-thetad)))/mp/(l*l)+lambda2*(dtheta-dthetad)  # noqa: E501
    return {"dkd1": dkd1, "dkd2": dkd2, "dkd3": dkd3, "u2": u2, "ddthetad": ddthetad}
