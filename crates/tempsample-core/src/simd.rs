//! AVX-512 versions of the sampler's hot loops, bit-identical to the scalar code.
//!
//! Five kernels, each over a block of 32 rows (4 vectors of 8 lanes):
//! - `draw_tasks_block`: the task draws (`mix64` of the task stream, then the alias table);
//! - `cursor_block`: without replacement, each row's position in its task's permutation (up
//!   to 16 tasks; rows where an epoch starts or ends are left to the scalar loop);
//! - `draw_uniform_block`: with replacement, the tasks, a uniform frame of each task and its
//!   guide slot (prefetched): ~50 scalar instructions a row, a few in vectors;
//! - `permuted_frames_block`: without replacement, the FE2 permutation of each row's position
//!   (its permutation's fields gathered per lane, the rare cycle walk per lane) and guide slot;
//! - `resolve_block`: the final entry lookup and the episode, frame and index columns.
//!
//! Everything is integer arithmetic, so the vector code computes exactly the scalar values (64x64
//! -> 128 products are assembled from 32x32 -> 64 ones); tests compare the two on every path.
//! Per-task tables sit in registers for up to 16 tasks and are gathered from memory beyond.
//!
//! The kernels are chosen at run time: the CPU must have AVX-512 F and DQ (`vpmullq`), and the
//! environment variable `TEMPSAMPLE_SIMD=0` turns them off (for A/B timings and debugging).

/// Whether the AVX-512 kernels may run on this CPU (and are not turned off).
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        let allowed = std::env::var("TEMPSAMPLE_SIMD").map_or(true, |v| v.trim() != "0");
        allowed && detected()
    })
}

#[cfg(target_arch = "x86_64")]
fn detected() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512dq")
}

#[cfg(not(target_arch = "x86_64"))]
fn detected() -> bool {
    false
}

/// Rows per call of the block kernels: 4 vectors of 8 (the lookup pipeline's block).
pub(crate) const ROWS: usize = 32;

/// A task's permutation slot before its epoch's permutation is made (the cursor kernel
/// leaves such rows to the scalar loop).
pub(crate) const NO_SLOT: u64 = u32::MAX as u64;

/// Tasks up to which the per-task tables live in vector registers (two of 8 lanes each) and a
/// lookup is one `vpermt2q`; beyond it the kernels gather from memory (about ten uops each).
pub(crate) const REGISTER_TASKS: usize = 16;

/// What the block kernels read: the streams' bases and plain pointers into tables that
/// outlive the kernel calls.
pub(crate) struct DrawTables {
    /// Weyl-sequence starts of the task and frame streams (see `CounterRng::base`).
    pub task_base: u64,
    pub frame_base: u64,
    /// The alias table: `alias_len` pairs of u64 (threshold, own | alias << 32).
    pub alias_columns: *const u64,
    pub alias_len: u64,
    /// Per task (`alias_len` of them): frames, guide offset, guide shift.
    pub task_frames: *const u64,
    pub guide_offsets: *const usize,
    pub guide_shift: *const u32,
    pub guide: *const u32,
    /// The same per-task values as 16-entry arrays when there are at most 16 tasks.
    small: Option<Box<SmallTables>>,
}

#[repr(C, align(64))]
struct SmallTables {
    threshold: [u64; REGISTER_TASKS],
    own_alias: [u64; REGISTER_TASKS],
    frames: [u64; REGISTER_TASKS],
    offset: [u64; REGISTER_TASKS],
    shift: [u64; REGISTER_TASKS],
}

impl DrawTables {
    /// # Safety
    /// `alias_columns` holds `alias_len` columns; `task_frames`, `guide_offsets` and
    /// `guide_shift` have `alias_len` entries each (one per task); all outlive the value.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn new(
        task_base: u64,
        frame_base: u64,
        alias_columns: *const u64,
        alias_len: u64,
        task_frames: *const u64,
        guide_offsets: *const usize,
        guide_shift: *const u32,
        guide: *const u32,
    ) -> Self {
        let m = alias_len as usize;
        let small = (m <= REGISTER_TASKS).then(|| {
            let mut s = Box::new(SmallTables {
                threshold: [0; REGISTER_TASKS],
                own_alias: [0; REGISTER_TASKS],
                frames: [0; REGISTER_TASKS],
                offset: [0; REGISTER_TASKS],
                shift: [0; REGISTER_TASKS],
            });
            for i in 0..m {
                // SAFETY: i < alias_len = the length of every table (the contract).
                unsafe {
                    s.threshold[i] = *alias_columns.add(2 * i);
                    s.own_alias[i] = *alias_columns.add(2 * i + 1);
                    s.frames[i] = *task_frames.add(i);
                    s.offset[i] = *guide_offsets.add(i) as u64;
                    s.shift[i] = *guide_shift.add(i) as u64;
                }
            }
            s
        });
        Self {
            task_base,
            frame_base,
            alias_columns,
            alias_len,
            task_frames,
            guide_offsets,
            guide_shift,
            guide,
            small,
        }
    }

    /// Whether this table is the one for `alias_columns` (the alias table of a segment).
    pub fn is_for(&self, alias_columns: *const u64) -> bool {
        std::ptr::eq(self.alias_columns, alias_columns)
    }
}

/// The fields of up to 16 permutations (indexed by their place in the pass's list) as 16-entry
/// arrays, so the permutation kernel reads them from registers instead of gathering 7 words a
/// lane (the gathers measured ~2 of the kernel's ~5 ns a row).
#[repr(C, align(64))]
pub(crate) struct SlotTables {
    n: [u64; REGISTER_TASKS],
    shift: [u64; REGISTER_TASKS],
    b: [u64; REGISTER_TASKS],
    keys: [[u64; REGISTER_TASKS]; crate::permutation::layout::ROUNDS],
    /// Slots `0..len` are filled.
    len: usize,
}

impl SlotTables {
    pub const SLOTS: usize = REGISTER_TASKS;

    pub fn new() -> Self {
        Self {
            n: [0; REGISTER_TASKS],
            shift: [0; REGISTER_TASKS],
            b: [0; REGISTER_TASKS],
            keys: [[0; REGISTER_TASKS]; crate::permutation::layout::ROUNDS],
            len: 0,
        }
    }

    /// Brings the tables up to `perms` (at most 16): a pass's list only grows between
    /// compactions, so only the new entries are copied; call [`clear`](Self::clear) when the
    /// list is rebuilt.
    pub fn sync(&mut self, perms: &[crate::permutation::FeistelPermutation]) {
        debug_assert!(perms.len() <= REGISTER_TASKS);
        for (slot, p) in perms.iter().enumerate().skip(self.len) {
            let (n, shift, b, keys) = p.fields();
            self.n[slot] = n;
            self.shift[slot] = shift;
            self.b[slot] = b;
            for (round, key) in keys.iter().enumerate() {
                self.keys[round][slot] = *key;
            }
        }
        self.len = self.len.max(perms.len());
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{
    cursor_block, draw_tasks_block, draw_uniform_block, permuted_frames_block, resolve_block,
};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{DrawTables, SlotTables, SmallTables, REGISTER_TASKS, ROWS};
    use crate::permutation::{layout, FeistelPermutation};
    use crate::rng::GOLDEN_GAMMA;
    use core::arch::x86_64::*;

    const LANES: usize = 8;

    /// `mix64` of each lane.
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    fn mix64(z: __m512i) -> __m512i {
        let z = _mm512_xor_si512(z, _mm512_srli_epi64::<30>(z));
        let z = _mm512_mullo_epi64(z, _mm512_set1_epi64(0xBF58_476D_1CE4_E5B9u64 as i64));
        let z = _mm512_xor_si512(z, _mm512_srli_epi64::<27>(z));
        let z = _mm512_mullo_epi64(z, _mm512_set1_epi64(0x94D0_49BB_1331_11EBu64 as i64));
        _mm512_xor_si512(z, _mm512_srli_epi64::<31>(z))
    }

    /// The high 64 bits of each lane's 64x64 product, from four 32x32 -> 64 products.
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    fn mul_hi(x: __m512i, y: __m512i) -> __m512i {
        let low32 = _mm512_set1_epi64(0xFFFF_FFFF);
        // The high halves moved down by a dword swap, not a shift: `vpmuludq` reads only the
        // low dword of each lane. (Written with shifts, LLVM recognises a 64x64 -> 128 multiply
        // and lowers it to eight scalar `mul`s.)
        let (xh, yh) = (
            _mm512_shuffle_epi32::<0b10_11_00_01>(x),
            _mm512_shuffle_epi32::<0b10_11_00_01>(y),
        );
        let ll = _mm512_mul_epu32(x, y);
        let lh = _mm512_mul_epu32(x, yh);
        let hl = _mm512_mul_epu32(xh, y);
        let hh = _mm512_mul_epu32(xh, yh);
        // The middle column: at most 3 * (2^32 - 1), no overflow.
        let mid = _mm512_add_epi64(
            _mm512_add_epi64(_mm512_srli_epi64::<32>(ll), _mm512_and_si512(lh, low32)),
            _mm512_and_si512(hl, low32),
        );
        _mm512_add_epi64(
            _mm512_add_epi64(hh, _mm512_srli_epi64::<32>(mid)),
            _mm512_add_epi64(_mm512_srli_epi64::<32>(lh), _mm512_srli_epi64::<32>(hl)),
        )
    }

    // The permutation kernel's `mul_hi_u32(h, b)` needs b < 2^32: true for tasks up to 2^62
    // frames, and the episode table holds at most MAX_FRAMES in all.
    const _: () = assert!(crate::episodes::MAX_FRAMES <= 1 << 62);

    /// `mul_hi` for `y < 2^32`, from two 32x32 -> 64 products: x * y = (xh * y) << 32 + xl * y,
    /// and xh * y + (xl * y >> 32) < 2^64 has no carry to lose.
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    fn mul_hi_u32(x: __m512i, y: __m512i) -> __m512i {
        let xh = _mm512_shuffle_epi32::<0b10_11_00_01>(x);
        let low = _mm512_srli_epi64::<32>(_mm512_mul_epu32(x, y));
        _mm512_srli_epi64::<32>(_mm512_add_epi64(_mm512_mul_epu32(xh, y), low))
    }

    /// Per-lane reads of the per-task tables (and of the alias columns, one per task).
    trait TaskTables {
        /// (threshold, own | alias << 32) of each lane's column.
        unsafe fn column(&self, column: __m512i) -> (__m512i, __m512i);
        /// Frames of each lane's task.
        unsafe fn frames(&self, task: __m512i) -> __m512i;
        /// (guide offset, guide shift) of each lane's task.
        unsafe fn guide(&self, task: __m512i) -> (__m512i, __m512i);
    }

    /// Gathers from the tables in memory.
    struct Gathered<'a>(&'a DrawTables);

    impl TaskTables for Gathered<'_> {
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        unsafe fn column(&self, column: __m512i) -> (__m512i, __m512i) {
            let pair = _mm512_slli_epi64::<1>(column);
            let base = self.0.alias_columns as *const i64;
            // SAFETY: column < alias_len, so both words of the column are in the table.
            unsafe {
                (
                    _mm512_i64gather_epi64::<8>(pair, base),
                    _mm512_i64gather_epi64::<8>(pair, base.add(1)),
                )
            }
        }

        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        unsafe fn frames(&self, task: __m512i) -> __m512i {
            // SAFETY: task < alias_len = the table's length.
            unsafe { _mm512_i64gather_epi64::<8>(task, self.0.task_frames as *const i64) }
        }

        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        unsafe fn guide(&self, task: __m512i) -> (__m512i, __m512i) {
            let t = self.0;
            // SAFETY: task < alias_len = the tables' length.
            unsafe {
                (
                    _mm512_i64gather_epi64::<8>(task, t.guide_offsets as *const i64),
                    _mm512_cvtepu32_epi64(_mm512_i64gather_epi32::<4>(
                        task,
                        t.guide_shift as *const i32,
                    )),
                )
            }
        }
    }

    /// A 16-entry table as two vectors of 8, for [`pick`].
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    fn load16(a: &[u64; 16]) -> [__m512i; 2] {
        // SAFETY: the array has 16 entries, read as two vectors of 8.
        unsafe {
            [
                _mm512_loadu_si512(a.as_ptr() as *const __m512i),
                _mm512_loadu_si512(a.as_ptr().add(8) as *const __m512i),
            ]
        }
    }

    /// [`SlotTables`] in registers.
    struct SlotRegisters {
        n: [__m512i; 2],
        shift: [__m512i; 2],
        b: [__m512i; 2],
        keys: [[__m512i; 2]; layout::ROUNDS],
    }

    impl SlotRegisters {
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        fn load(s: &SlotTables) -> Self {
            Self {
                n: load16(&s.n),
                shift: load16(&s.shift),
                b: load16(&s.b),
                keys: std::array::from_fn(|i| load16(&s.keys[i])),
            }
        }
    }

    /// The tables in registers (at most 16 tasks): a lookup is one two-register permute.
    struct InRegisters {
        threshold: [__m512i; 2],
        own_alias: [__m512i; 2],
        frames: [__m512i; 2],
        offset: [__m512i; 2],
        shift: [__m512i; 2],
    }

    impl InRegisters {
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        fn load(s: &SmallTables) -> Self {
            Self {
                threshold: load16(&s.threshold),
                own_alias: load16(&s.own_alias),
                frames: load16(&s.frames),
                offset: load16(&s.offset),
                shift: load16(&s.shift),
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    fn pick(table: &[__m512i; 2], index: __m512i) -> __m512i {
        _mm512_permutex2var_epi64(table[0], index, table[1])
    }

    impl TaskTables for InRegisters {
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        unsafe fn column(&self, column: __m512i) -> (__m512i, __m512i) {
            (pick(&self.threshold, column), pick(&self.own_alias, column))
        }

        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        unsafe fn frames(&self, task: __m512i) -> __m512i {
            pick(&self.frames, task)
        }

        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        unsafe fn guide(&self, task: __m512i) -> (__m512i, __m512i) {
            (pick(&self.offset, task), pick(&self.shift, task))
        }
    }

    /// The alias draw (`AliasView::draw`) of each lane's uniform value.
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    unsafe fn alias_draw(tables: &impl TaskTables, m: __m512i, x: __m512i) -> __m512i {
        let column = mul_hi(x, m);
        let fraction = _mm512_mullo_epi64(x, m);
        // SAFETY: column < m = alias_len.
        let (threshold, own_alias) = unsafe { tables.column(column) };
        let keep = _mm512_cmplt_epu64_mask(fraction, threshold);
        // Little-endian (x86): `own` is the low half of the column's second word.
        let own = _mm512_and_si512(own_alias, _mm512_set1_epi64(0xFFFF_FFFF));
        let alias = _mm512_srli_epi64::<32>(own_alias);
        _mm512_mask_blend_epi64(keep, alias, own)
    }

    /// Each lane's Weyl-sequence value for counters g0 + lane (`CounterRng::at` before mixing).
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    fn weyl(base: u64, g0: u64) -> __m512i {
        let first = base.wrapping_add(g0.wrapping_add(1).wrapping_mul(GOLDEN_GAMMA));
        let lanes = _mm512_mullo_epi64(
            _mm512_set_epi64(7, 6, 5, 4, 3, 2, 1, 0),
            _mm512_set1_epi64(GOLDEN_GAMMA as i64),
        );
        _mm512_add_epi64(_mm512_set1_epi64(first as i64), lanes)
    }

    /// Tasks of samples `g0..g0 + ROWS` (`AliasView::draw` of the task stream).
    ///
    /// # Safety
    /// The CPU has AVX-512 F and DQ; `t` satisfies [`DrawTables::new`]'s contract.
    #[target_feature(enable = "avx512f,avx512dq")]
    pub(crate) unsafe fn draw_tasks_block(t: &DrawTables, g0: u64, tasks: &mut [u32; ROWS]) {
        // SAFETY: the caller's contract, passed on.
        unsafe {
            match &t.small {
                Some(small) => tasks_block(t, &InRegisters::load(small), g0, tasks),
                None => tasks_block(t, &Gathered(t), g0, tasks),
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    unsafe fn tasks_block(
        t: &DrawTables,
        lookups: &impl TaskTables,
        g0: u64,
        tasks: &mut [u32; ROWS],
    ) {
        let step = _mm512_set1_epi64(GOLDEN_GAMMA.wrapping_mul(LANES as u64) as i64);
        let m = _mm512_set1_epi64(t.alias_len as i64);
        let mut w = weyl(t.task_base, g0);
        for v in 0..ROWS / LANES {
            // SAFETY: as in `uniform_block`.
            unsafe {
                let task = alias_draw(lookups, m, mix64(w));
                _mm256_storeu_si256(
                    tasks.as_mut_ptr().add(v * LANES) as *mut __m256i,
                    _mm512_cvtepi64_epi32(task),
                );
            }
            w = _mm512_add_epi64(w, step);
        }
    }

    /// Rows of samples `g0..g0 + ROWS` with replacement (`UniformFrames::draw`, then
    /// `guide_slot`): tasks into `task_out[0..ROWS]` (as i64) and `tasks`, frames of the task
    /// into `frames`, guide slots into `slots`, each slot's guide word prefetched.
    ///
    /// # Safety
    /// The CPU has AVX-512 F and DQ; `t` satisfies [`DrawTables::new`]'s contract; `task_out`
    /// is valid for `ROWS` writes.
    #[target_feature(enable = "avx512f,avx512dq")]
    pub(crate) unsafe fn draw_uniform_block(
        t: &DrawTables,
        g0: u64,
        task_out: *mut i64,
        tasks: &mut [u32; ROWS],
        frames: &mut [u64; ROWS],
        slots: &mut [usize; ROWS],
    ) {
        // SAFETY: the caller's contract, passed on.
        unsafe {
            match &t.small {
                Some(small) => uniform_block(
                    t,
                    &InRegisters::load(small),
                    g0,
                    task_out,
                    tasks,
                    frames,
                    slots,
                ),
                None => uniform_block(t, &Gathered(t), g0, task_out, tasks, frames, slots),
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    unsafe fn uniform_block(
        t: &DrawTables,
        lookups: &impl TaskTables,
        g0: u64,
        task_out: *mut i64,
        tasks: &mut [u32; ROWS],
        frames: &mut [u64; ROWS],
        slots: &mut [usize; ROWS],
    ) {
        let step = _mm512_set1_epi64(GOLDEN_GAMMA.wrapping_mul(LANES as u64) as i64);
        let m = _mm512_set1_epi64(t.alias_len as i64);
        let mut wt = weyl(t.task_base, g0);
        let mut wf = weyl(t.frame_base, g0);
        for v in 0..ROWS / LANES {
            // SAFETY (lookups, stores): tasks are < alias_len, the tables have one entry per
            // task, and lanes v*8..v*8+8 are inside the 32-entry arrays and `task_out`.
            unsafe {
                let task = alias_draw(lookups, m, mix64(wt));
                let n = lookups.frames(task);
                let (offset, shift) = lookups.guide(task);
                let k = mul_hi(mix64(wf), n);
                let slot = _mm512_add_epi64(offset, _mm512_srlv_epi64(k, shift));
                _mm512_storeu_si512(task_out.add(v * LANES) as *mut __m512i, task);
                _mm256_storeu_si256(
                    tasks.as_mut_ptr().add(v * LANES) as *mut __m256i,
                    _mm512_cvtepi64_epi32(task),
                );
                _mm512_storeu_si512(frames.as_mut_ptr().add(v * LANES) as *mut __m512i, k);
                _mm512_storeu_si512(slots.as_mut_ptr().add(v * LANES) as *mut __m512i, slot);
            }
            wt = _mm512_add_epi64(wt, step);
            wf = _mm512_add_epi64(wf, step);
        }
        for &slot in slots.iter() {
            // A prefetch never faults, whatever the address.
            _mm_prefetch::<_MM_HINT_T0>(t.guide.wrapping_add(slot) as *const i8);
        }
    }

    /// One permutation per lane: the fields `FeistelPermutation::encrypt` reads.
    #[derive(Clone, Copy)]
    struct Lanes {
        n: __m512i,
        shift: __m512i,
        b: __m512i,
        keys: [__m512i; layout::ROUNDS],
    }

    impl Lanes {
        /// The permutations `perm` (indices into `perms`) of each lane.
        ///
        /// # Safety
        /// Each lane's `perm` indexes a permutation of `perms`.
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        unsafe fn gather(perms: *const i64, perm: __m512i) -> Self {
            let words = _mm512_mullo_epi64(perm, _mm512_set1_epi64(layout::WORDS as i64));
            // SAFETY: the fields of permutation `perm` (the contract).
            let field = |offset: usize| unsafe {
                _mm512_i64gather_epi64::<8>(words, perms.wrapping_add(offset))
            };
            Self {
                n: field(layout::N),
                shift: field(layout::SHIFT),
                b: field(layout::B),
                keys: std::array::from_fn(|i| field(layout::KEYS + i)),
            }
        }

        /// The permutations `perm` (< 16) of each lane, from tables in registers.
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        fn pick(tables: &SlotRegisters, perm: __m512i) -> Self {
            Self {
                n: pick(&tables.n, perm),
                shift: pick(&tables.shift, perm),
                b: pick(&tables.b, perm),
                keys: std::array::from_fn(|i| pick(&tables.keys[i], perm)),
            }
        }

        /// `FeistelPermutation::encrypt` of each lane.
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        fn encrypt(&self, x: __m512i) -> __m512i {
            let one = _mm512_set1_epi64(1);
            let a_mask = _mm512_sub_epi64(_mm512_sllv_epi64(one, self.shift), one);
            let top_shift = _mm512_and_si512(
                _mm512_sub_epi64(_mm512_set1_epi64(64), self.shift),
                _mm512_set1_epi64(63),
            );
            let multiplier = _mm512_set1_epi64(layout::MULTIPLIER as i64);
            let mut left = _mm512_and_si512(x, a_mask);
            let mut right = _mm512_srlv_epi64(x, self.shift);
            for (i, &key) in self.keys.iter().enumerate() {
                let h = _mm512_mullo_epi64(
                    _mm512_add_epi64(_mm512_xor_si512(right, key), _mm512_srli_epi64::<32>(key)),
                    multiplier,
                );
                let next = if i % 2 == 0 {
                    _mm512_and_si512(
                        _mm512_add_epi64(left, _mm512_srlv_epi64(h, top_shift)),
                        a_mask,
                    )
                } else {
                    // b = ceil(n / 2^k) <= 2^ceil(bits(n - 1) / 2) < 2^32 (n <= MAX_FRAMES, asserted above).
                    let sum = _mm512_add_epi64(left, mul_hi_u32(h, self.b));
                    let wrap = _mm512_cmpge_epu64_mask(sum, self.b);
                    _mm512_mask_sub_epi64(sum, wrap, sum, self.b)
                };
                left = right;
                right = next;
            }
            _mm512_or_si512(left, _mm512_sllv_epi64(right, self.shift))
        }

        /// `FeistelPermutation::apply` of each lane: the image of `position` (< n). Lanes
        /// that leave the range walk the cycle, as in the scalar code.
        #[inline]
        #[target_feature(enable = "avx512f,avx512dq")]
        fn apply(&self, position: __m512i) -> __m512i {
            let x = self.encrypt(position);
            let out = _mm512_cmpge_epu64_mask(x, self.n);
            if out == 0 {
                x
            } else {
                self.walk(x, out)
            }
        }

        /// The rare cycle walk, out of line so that `apply` stays small enough to inline.
        #[cold]
        #[inline(never)]
        #[target_feature(enable = "avx512f,avx512dq")]
        fn walk(&self, mut x: __m512i, mut out: __mmask8) -> __m512i {
            while out != 0 {
                x = _mm512_mask_mov_epi64(x, out, self.encrypt(x));
                out &= _mm512_cmpge_epu64_mask(x, self.n);
            }
            x
        }
    }

    /// `PermutedFrames::frame` of each row of a block, then its guide slot (prefetched): the
    /// rows' permutation indices are `perm`, their positions `k`, which become the frames.
    ///
    /// # Safety
    /// The CPU has AVX-512 F and DQ; `t` satisfies [`DrawTables::new`]'s contract; each row's
    /// `perm` indexes a permutation in `perms`, its task is below `t.alias_len`, and its
    /// position is below its permutation's length; `slot_tables`, if given, holds all of
    /// `perms` (at most 16).
    #[target_feature(enable = "avx512f,avx512dq")]
    pub(crate) unsafe fn permuted_frames_block(
        t: &DrawTables,
        perms: &[FeistelPermutation],
        slot_tables: Option<&SlotTables>,
        tasks: &[u32; ROWS],
        perm: &[u32; ROWS],
        k: &mut [u64; ROWS],
        slots: &mut [usize; ROWS],
    ) {
        // SAFETY: the caller's contract, passed on.
        unsafe {
            match &t.small {
                Some(small) => permuted_block(
                    t,
                    &InRegisters::load(small),
                    perms,
                    slot_tables,
                    tasks,
                    perm,
                    k,
                    slots,
                ),
                None => permuted_block(t, &Gathered(t), perms, slot_tables, tasks, perm, k, slots),
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn permuted_block(
        t: &DrawTables,
        lookups: &impl TaskTables,
        perms: &[FeistelPermutation],
        slot_tables: Option<&SlotTables>,
        tasks: &[u32; ROWS],
        perm: &[u32; ROWS],
        k: &mut [u64; ROWS],
        slots: &mut [usize; ROWS],
    ) {
        let base = perms.as_ptr() as *const i64;
        let registers = slot_tables.map(|s| SlotRegisters::load(s));
        for v in 0..ROWS / LANES {
            // SAFETY: lanes v*8..v*8+8 of the 32-entry arrays; the rest is the contract.
            unsafe {
                let load32 = |a: &[u32; ROWS]| {
                    _mm512_cvtepu32_epi64(_mm256_loadu_si256(
                        a.as_ptr().add(v * LANES) as *const __m256i
                    ))
                };
                let task = load32(tasks);
                let position = _mm512_loadu_si512(k.as_ptr().add(v * LANES) as *const __m512i);
                let lanes = match &registers {
                    Some(r) => Lanes::pick(r, load32(perm)),
                    None => Lanes::gather(base, load32(perm)),
                };
                let frame = lanes.apply(position);
                let (offset, shift) = lookups.guide(task);
                let slot = _mm512_add_epi64(offset, _mm512_srlv_epi64(frame, shift));
                _mm512_storeu_si512(k.as_mut_ptr().add(v * LANES) as *mut __m512i, frame);
                _mm512_storeu_si512(slots.as_mut_ptr().add(v * LANES) as *mut __m512i, slot);
            }
        }
        for &slot in slots.iter() {
            // A prefetch never faults, whatever the address.
            _mm_prefetch::<_MM_HINT_T0>(t.guide.wrapping_add(slot) as *const i8);
        }
    }

    /// The sequential step without replacement (`PermutedFrames::draw`) for the rows of a block
    /// whose task neither starts nor ends an epoch, with at most 16 tasks: each row takes its
    /// task's position plus its rank among the block's earlier rows of that task, and its
    /// task's permutation slot. Writes the tasks to `task_out` (as i64) and `block_task`, the
    /// positions to `k`, the slots to `tag`, and advances `pos` past the rows done. Works a
    /// vector of 8 rows at a time and stops at the first vector with a row whose task has no
    /// slot yet (`NO_SLOT`) or reaches the end of its epoch; returns the rows done (a multiple
    /// of 8), leaving the rest to the caller's scalar loop. Returns 0 with more than 16 tasks.
    ///
    /// Ranks come from per-task counts packed 4 bits a task in one u64 a lane (a vector's 8
    /// rows count at most 8 of a task), summed across lanes as a prefix: no store-to-load
    /// chain through the cursors, unlike the scalar loop.
    ///
    /// # Safety
    /// The CPU has AVX-512 F and DQ; `t` satisfies [`DrawTables::new`]'s contract; every task
    /// is below `t.alias_len`; `task_out` is valid for `ROWS` writes.
    #[target_feature(enable = "avx512f,avx512dq")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn cursor_block(
        t: &DrawTables,
        tasks: &[u32; ROWS],
        pos: &mut [u64; REGISTER_TASKS],
        slot: &[u64; REGISTER_TASKS],
        task_out: *mut i64,
        block_task: &mut [u32; ROWS],
        k: &mut [u64; ROWS],
        tag: &mut [u32; ROWS],
    ) -> usize {
        let Some(small) = &t.small else {
            return 0;
        };
        let frames = load16(&small.frames);
        let slots = load16(slot);
        let mut cursor = load16(pos);
        let zero = _mm512_setzero_si512();
        let one = _mm512_set1_epi64(1);
        let nibble = _mm512_set1_epi64(0xF);
        let no_slot = _mm512_set1_epi64(super::NO_SLOT as i64);
        let low_shifts = _mm512_set_epi64(28, 24, 20, 16, 12, 8, 4, 0);
        let high_shifts = _mm512_set_epi64(60, 56, 52, 48, 44, 40, 36, 32);
        let mut done = 0;
        for v in 0..ROWS / LANES {
            // SAFETY: lanes v*8..v*8+8 of the 32-entry arrays and of `task_out`.
            unsafe {
                let task32 = _mm256_loadu_si256(tasks.as_ptr().add(v * LANES) as *const __m256i);
                let task = _mm512_cvtepu32_epi64(task32);
                let shift = _mm512_slli_epi64::<2>(task);
                // Inclusive prefix over the lanes of each lane's one-hot count.
                let own = _mm512_sllv_epi64(one, shift);
                let mut sum = _mm512_add_epi64(own, _mm512_alignr_epi64::<7>(own, zero));
                sum = _mm512_add_epi64(sum, _mm512_alignr_epi64::<6>(sum, zero));
                sum = _mm512_add_epi64(sum, _mm512_alignr_epi64::<4>(sum, zero));
                let earlier = _mm512_sub_epi64(sum, own);
                let rank = _mm512_and_si512(_mm512_srlv_epi64(earlier, shift), nibble);
                let position = _mm512_add_epi64(pick(&cursor, task), rank);
                let row_slot = pick(&slots, task);
                let stop =
                    _mm512_cmpge_epu64_mask(_mm512_add_epi64(position, one), pick(&frames, task))
                        | _mm512_cmpeq_epi64_mask(row_slot, no_slot);
                if stop != 0 {
                    break;
                }
                let total = _mm512_permutexvar_epi64(_mm512_set1_epi64(7), sum);
                cursor = [
                    _mm512_add_epi64(
                        cursor[0],
                        _mm512_and_si512(_mm512_srlv_epi64(total, low_shifts), nibble),
                    ),
                    _mm512_add_epi64(
                        cursor[1],
                        _mm512_and_si512(_mm512_srlv_epi64(total, high_shifts), nibble),
                    ),
                ];
                _mm512_storeu_si512(task_out.add(v * LANES) as *mut __m512i, task);
                _mm256_storeu_si256(
                    block_task.as_mut_ptr().add(v * LANES) as *mut __m256i,
                    task32,
                );
                _mm512_storeu_si512(k.as_mut_ptr().add(v * LANES) as *mut __m512i, position);
                _mm256_storeu_si256(
                    tag.as_mut_ptr().add(v * LANES) as *mut __m256i,
                    _mm512_cvtepi64_epi32(row_slot),
                );
            }
            done += LANES;
        }
        // SAFETY: two vectors of 8 into the 16-entry array.
        unsafe {
            _mm512_storeu_si512(pos.as_mut_ptr() as *mut __m512i, cursor[0]);
            _mm512_storeu_si512(pos.as_mut_ptr().add(8) as *mut __m512i, cursor[1]);
        }
        done
    }

    /// The lookup's last step for a block (`LookupView::locate_in` on each row's window, then
    /// the episode, frame and index columns), for windows of up to 3 entries; returns the
    /// mask of rows (bit j for row j) with wider windows, which the caller resolves itself.
    ///
    /// # Safety
    /// The CPU has AVX-512 F and DQ; `entries` points to the table's entries (pairs of u64:
    /// head, tail), each row's `lo..=hi` is the window of its frame `k`; the outputs are
    /// valid for `ROWS` writes.
    #[target_feature(enable = "avx512f,avx512dq")]
    pub(crate) unsafe fn resolve_block(
        entries: *const u64,
        lo: &[u32; ROWS],
        hi: &[u32; ROWS],
        k: &[u64; ROWS],
        episode_out: *mut i64,
        frame_out: *mut i64,
        index_out: *mut i64,
    ) -> u32 {
        use crate::episodes::entry_layout::{EPISODE_LOW_BITS, EPISODE_LOW_MASK, GLOBAL_MASK};
        let heads = entries as *const i64;
        let tails = heads.wrapping_add(1);
        let one = _mm512_set1_epi64(1);
        let mut wide = 0u32;
        for v in 0..ROWS / LANES {
            // SAFETY: lanes v*8..v*8+8 of the 32-entry arrays and outputs; entries lo..=hi
            // exist (the contract), and so does every index gathered below.
            unsafe {
                let load32 = |a: &[u32; ROWS]| {
                    _mm512_cvtepu32_epi64(_mm256_loadu_si256(
                        a.as_ptr().add(v * LANES) as *const __m256i
                    ))
                };
                let (lo, hi) = (load32(lo), load32(hi));
                let k = _mm512_loadu_si512(k.as_ptr().add(v * LANES) as *const __m512i);
                wide |= (_mm512_cmpgt_epu64_mask(_mm512_sub_epi64(hi, lo), _mm512_set1_epi64(2))
                    as u32)
                    << (v * LANES);
                // Entry i's head sits at word 2i.
                let key = _mm512_or_si512(
                    _mm512_slli_epi64::<EPISODE_LOW_BITS>(k),
                    _mm512_set1_epi64(EPISODE_LOW_MASK as i64),
                );
                // max(hi - 1, lo) with hi - 1 saturating at 0 (hi = 0 is the table's first entry).
                let before = _mm512_max_epu64(_mm512_sub_epi64(_mm512_max_epu64(hi, one), one), lo);
                let after_hi = _mm512_cmpgt_epu64_mask(
                    _mm512_i64gather_epi64::<8>(_mm512_slli_epi64::<1>(hi), heads),
                    key,
                );
                let after_before = _mm512_cmpgt_epu64_mask(
                    _mm512_i64gather_epi64::<8>(_mm512_slli_epi64::<1>(before), heads),
                    key,
                );
                // j = hi - [head(hi) > key] - [head(max(hi - 1, lo)) > key]; wide rows get a
                // clamped, unused j (redone by the caller).
                let j = _mm512_mask_sub_epi64(hi, after_hi, hi, one);
                let j = _mm512_mask_sub_epi64(j, after_before, j, one);
                let j = _mm512_max_epu64(j, lo);
                let words = _mm512_slli_epi64::<1>(j);
                let head = _mm512_i64gather_epi64::<8>(words, heads);
                let tail = _mm512_i64gather_epi64::<8>(words, tails);
                let frame = _mm512_sub_epi64(k, _mm512_srli_epi64::<EPISODE_LOW_BITS>(head));
                let episode = _mm512_or_si512(
                    _mm512_and_si512(head, _mm512_set1_epi64(EPISODE_LOW_MASK as i64)),
                    _mm512_slli_epi64::<EPISODE_LOW_BITS>(_mm512_srli_epi64::<40>(tail)),
                );
                let index = _mm512_add_epi64(
                    _mm512_and_si512(tail, _mm512_set1_epi64(GLOBAL_MASK as i64)),
                    frame,
                );
                _mm512_storeu_si512(episode_out.add(v * LANES) as *mut __m512i, episode);
                _mm512_storeu_si512(frame_out.add(v * LANES) as *mut __m512i, frame);
                _mm512_storeu_si512(index_out.add(v * LANES) as *mut __m512i, index);
            }
        }
        wide
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::episodes::{Entry, MAX_FRAMES};

    /// The resolve kernel reads entries inside each row's window only: rows whose window is
    /// entry 0 alone (hi = 0) must not look at the word before the table. Here that word is a
    /// sentinel that starts after every frame, so a read of it would move the row.
    #[test]
    fn resolve_stays_inside_windows() {
        if !available() {
            return;
        }
        let mut entries = vec![Entry::new(MAX_FRAMES - 1, 0, 99)];
        entries.extend((0..8).map(|e| Entry::new(10 * e, 1000 + 10 * e, e as u32)));
        let table = &entries[1..];
        // Row j: windows (0, 0), (0, 1), (1, 2) and (2, 4) in turn, a frame inside each.
        let windows = [(0u32, 0u32, 0u64), (0, 1, 15), (1, 2, 12), (2, 4, 37)];
        let (mut lo, mut hi, mut k) = ([0u32; ROWS], [0u32; ROWS], [0u64; ROWS]);
        for j in 0..ROWS {
            let (l, h, f) = windows[j % 4];
            (lo[j], hi[j], k[j]) = (l, h, f + (j / 4) as u64 % 3);
        }
        let (mut episode, mut frame, mut index) = ([0i64; ROWS], [0i64; ROWS], [0i64; ROWS]);
        // SAFETY: the CPU has the features (checked); windows and frames match the table.
        let wide = unsafe {
            resolve_block(
                table.as_ptr() as *const u64,
                &lo,
                &hi,
                &k,
                episode.as_mut_ptr(),
                frame.as_mut_ptr(),
                index.as_mut_ptr(),
            )
        };
        assert_eq!(wide, 0);
        for j in 0..ROWS {
            let e = (k[j] / 10) as i64;
            assert_eq!(
                (episode[j], frame[j], index[j]),
                (e, k[j] as i64 - 10 * e, 1000 + k[j] as i64),
                "row {j}"
            );
        }
    }
}
