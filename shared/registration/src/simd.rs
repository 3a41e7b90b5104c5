//! Run-time selection of the vector unit: users build without `target-cpu=native`, so a hot function
//! is compiled three times (AVX-512, AVX2 + FMA, baseline) and the widest the CPU has is called.

/// Defines `fn NAME[<T: Bound>](args) [-> R] { body }` whose body is compiled for AVX-512, AVX2 + FMA
/// and the baseline, dispatched on the running CPU. Rust never contracts `a * b + c` into an FMA, so
/// the three give the same bits unless the body asks for `mul_add`.
#[macro_export]
macro_rules! simd_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident ( $($arg:ident : $ty:ty),* ) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn generic($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw,fma,avx2")]
                unsafe fn avx512($($arg: $ty),*) $(-> $ret)? { generic($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { generic($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512vl") && std::arch::is_x86_feature_detected!("avx512bw") {
                    // SAFETY: the CPU supports the features `avx512` was compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features `avx2` was compiled for.
                    return unsafe { avx2($($arg),*) };
                }
            }
            generic($($arg),*)
        }
    };
    // the same for a function with one type parameter
    ($(#[$meta:meta])* $vis:vis fn $name:ident <$g:ident : $bound:path> ( $($arg:ident : $ty:ty),* $(,)? ) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name<$g: $bound>($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn generic<$g: $bound>($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw,fma,avx2")]
                unsafe fn avx512<$g: $bound>($($arg: $ty),*) $(-> $ret)? { generic::<$g>($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2<$g: $bound>($($arg: $ty),*) $(-> $ret)? { generic::<$g>($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512vl") && std::arch::is_x86_feature_detected!("avx512bw") {
                    // SAFETY: the CPU supports the features `avx512` was compiled for.
                    return unsafe { avx512::<$g>($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features `avx2` was compiled for.
                    return unsafe { avx2::<$g>($($arg),*) };
                }
            }
            generic::<$g>($($arg),*)
        }
    };
}
