/* Shared by core_fuzz.c (the checks, also the libFuzzer entry) and core_fuzz_main.c (the gcc driver). */
#ifndef OP_CORE_FUZZ_H
#define OP_CORE_FUZZ_H

#include <stddef.h>
#include <stdio.h>
#include <stdint.h>

#include "../../pipeline/core/pose.h"

#define OP_FUZZ_NDOUBLES 208
#define OP_FUZZ_INPUT_BYTES (8 + 8 * OP_FUZZ_NDOUBLES)

/* run every entry point on one input; abort()s on an invariant violation */
int op_fuzz_one(const uint8_t *data, size_t size);

/* preset pose target (0 rect, 1 1u, 2 3u), points optionally perturbed (3n doubles); returns init's result */
int op_fuzz_pose_target(int which, const double *perturb, op_pose_target *tg);

/* survey mode: count invariant violations instead of aborting on the first */
void op_fuzz_survey(int on);
void op_fuzz_survey_report(FILE *fh);
unsigned long long op_fuzz_violations(void);

#endif
