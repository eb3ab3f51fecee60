/* curvvae.models._fused_vae_v3: _fused_vae.c built for x86-64-v3 (AVX2, FMA); setup.py compiles this
 * file with -march=x86-64-v3 and fused.py imports it where the CPU runs that level. */
#define FUSED_MODULE _fused_vae_v3
#define FUSED_VARIANT "x86-64-v3"
#include "_fused_vae.c"
