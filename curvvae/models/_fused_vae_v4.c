/* curvvae.models._fused_vae_v4: _fused_vae.c built for x86-64-v4 (AVX-512: 32 vector registers);
 * setup.py compiles this file with -march=x86-64-v4 and fused.py imports it where the CPU runs that level. */
#define FUSED_MODULE _fused_vae_v4
#define FUSED_VARIANT "x86-64-v4"
#include "_fused_vae.c"
