/* fusionkit/frames.py's attitude conversions of recorded references, row by row (fusionkit/native/frames.py).
 * No estimator code; not part of the FMUs (fusionkit/fmu/export.py lists the files they compile). */
#ifndef FUSIONKIT_FRAMES_H
#define FUSIONKIT_FRAMES_H

/* convert_attitude on n rows q (n, 4), scalar first: out = canonical(q_c * q * q_m_conj), the products
 * in rotations.quat_mul's order, canonical: negated when the scalar part is negative. out may be q. */
void fk_convert_attitude(long n, const double *q, const double q_c[4], const double q_m_conj[4], double *out);
/* attitude_values on n rows q (n, 4): out (n, 7) = roll, pitch, heading (rotations.quat_to_euler's, that
 * is scipy's ZYX as_euler), then the normalised canonical quaternion; all NaN for a row with a NaN or
 * infinity; NaN angles for a row of zero norm after normalising. */
void fk_attitude_values(long n, const double *q, double *out);

#endif
